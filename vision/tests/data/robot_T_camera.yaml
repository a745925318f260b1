%YAML:1.0
---
# Camera on a mast, looking along the robot's +x axis, 0.8 m above the base, 0.1 m behind it.
robot_T_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 0., 0., 1., -0.1,
           -1., 0., 0., 0.,
           0., -1., 0., 0.8,
           0., 0., 0., 1. ]
