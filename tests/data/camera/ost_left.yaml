image_width: 640
image_height: 480
camera_name: narrow_stereo/left
camera_matrix:
  rows: 3
  cols: 3
  data: [452.000000, 0.000000, 321.300000, 0.000000, 451.200000, 238.200000, 0.000000, 0.000000, 1.000000]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.152000, 0.061000, 0.000600, -0.000400, 0.000000]
rectification_matrix:
  rows: 3
  cols: 3
  data: [0.999959, 0.005000, -0.007500, -0.005000, 0.999988, 0.000000, 0.007500, 0.000037, 0.999972]
projection_matrix:
  rows: 3
  cols: 4
  data: [430.000000, 0.000000, 311.500000, 0.000000, 0.000000, 430.000000, 240.500000, 0.000000, 0.000000, 0.000000, 1.000000, 0.000000]
