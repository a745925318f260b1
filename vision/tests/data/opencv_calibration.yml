%YAML:1.0
---
calibration_time: "Tue 09 Dec 2025 14:02:11 CET"
nframes: 24
image_width: 1280
image_height: 720
board_width: 9
board_height: 6
square_size: 2.5000000000000001e-02
flags: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 9.1234567890123451e+02, 0., 6.4012345678901238e+02, 0.,
       9.1876543210987653e+02, 3.6198765432109880e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -2.6637260909660682e-01, 8.8588898922304653e-02,
       1.7831947042852964e-03, -2.8122100441115472e-04,
       -1.3839153080878486e-02 ]
avg_reprojection_error: 3.9259098975581364e-01
