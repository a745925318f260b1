%YAML:1.0
---
# The insertion's R2 camera `cam_r2`: cam0's RealSense-D435-like colour camera (1280×720) placed
# where the thesis's was relative to the port (method.md §14.2, eq. 6.14: camera at
# (0.289, 0.997, 0.0259) m, target at (0.443, 0.389, 0.0362) m, 0.63 m apart), here relative to
# the simulator's port at (0.4428, 0.8496, 0.38) m: the camera at (0.2888, 1.4576, 0.3697) m,
# looking at the port nearly along the insertion axis (world −y), level.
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
   data: [ -0.969387557962, 0.004031689851, 0.245502561994, 0.2888, -0.245535664352, -0.015917320969, -0.969256868134, 1.4576, 0.0, -0.999865183097, 0.016419976549, 0.3697, 0.0, 0.0, 0.0, 1.0 ]
