<?xml version="1.0"?>
<opencv_storage>
<camera_name>wrist_cam</camera_name>
<image_width>640</image_width>
<image_height>480</image_height>
<camera_matrix type_id="opencv-matrix">
  <rows>3</rows>
  <cols>3</cols>
  <dt>d</dt>
  <data>
    6.1525e+02 0. 3.1975e+02 0. 6.1650e+02 2.4125e+02 0. 0. 1.</data></camera_matrix>
<dist_coeffs type_id="opencv-matrix">
  <rows>1</rows>
  <cols>8</cols>
  <dt>d</dt>
  <data>
    1.25e-01 -2.5e-01 1.0e-03 -2.0e-03 5.0e-02 1.5e-01 -1.25e-01 2.5e-02</data></dist_coeffs>
<robot_T_camera type_id="opencv-matrix">
  <rows>4</rows>
  <cols>4</cols>
  <dt>d</dt>
  <data>
    1. 0. 0. 5.0e-01
    0. -1. 0. 0.
    0. 0. -1. 1.2
    0. 0. 0. 1.</data></robot_T_camera>
</opencv_storage>
