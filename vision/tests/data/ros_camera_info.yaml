image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [612.34567, 0., 318.76543, 0., 613.98765, 242.12345, 0., 0., 1.]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.101234, -0.212345, 0.000123, -0.000456, 0.]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1., 0., 0., 0., 1., 0., 0., 0., 1.]
projection_matrix:
  rows: 3
  cols: 4
  data: [620.5, 0., 318.5, 0., 0., 621.25, 242.75, 0., 0., 0., 1., 0.]
