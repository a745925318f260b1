%YAML:1.0
---
# Calibration of the example camera `cam0` (a RealSense-D435-like colour camera at 1280×720),
# in OpenCV's FileStorage format as `cv::FileStorage` / the calibration tools write it.
# robot_T_camera maps points in the camera's optical frame (x right, y down, z forward, m) into
# the robot base frame: here the camera is 0.65 m from the workbench, looking down at about 40°.
camera_name: cam0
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
   data: [ 1, 0, 0, 0.55000000000000004, -0, -0.6431920864232733, 0.76570486478961108, -0.40000000000000002, 0, -0.76570486478961108, -0.6431920864232733, 0.41999999999999998, 0, 0, 0, 1 ]
