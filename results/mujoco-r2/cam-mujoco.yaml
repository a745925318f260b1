%YAML:1.0
---
# R2's camera `cam_r2` on the MuJoCo Panda: cam-insertion.yaml's camera (placed where the
# thesis's was relative to its port, 0.63 m away, method.md §14.2) moved rigidly with the port
# from the simulator's (0.4428, 0.8496, 0.38) m, facing world +y, to the arm's (0.31, 0, 0.285) m,
# facing up: the camera at (0.156, 0.0103, 0.893) m, looking down at the port nearly along the
# insertion axis (world −z).
# robot_T_camera maps the camera's optical frame (x right, y down, z forward, m) into the world.
camera_name: cam_r2
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 910., 0., 641.29999999999995, 0., 908., 362.69999999999999, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.11, -0.23999999999999999, 5.9999999999999995e-04, -4.0000000000000002e-04, 0.089999999999999997 ]
robot_T_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ -0.969387557962, 0.004031689851, 0.245502561994, 0.156, 0.0, 0.999865183097, -0.016419976549, 0.0103, -0.245535664352, -0.015917320969, -0.969256868134, 0.893, 0.0, 0.0, 0.0, 1.0 ]
