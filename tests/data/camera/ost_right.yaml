image_width: 640
image_height: 480
camera_name: narrow_stereo/right
camera_matrix:
  rows: 3
  cols: 3
  data: [449.600000, 0.000000, 317.800000, 0.000000, 449.900000, 241.600000, 0.000000, 0.000000, 1.000000]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.148000, 0.057000, -0.000300, 0.000500, 0.000000]
rectification_matrix:
  rows: 3
  cols: 3
  data: [0.999903, 0.002856, -0.013619, -0.002906, 0.999989, -0.003647, 0.013608, 0.003687, 0.999901]
projection_matrix:
  rows: 3
  cols: 4
  data: [430.000000, 0.000000, 311.500000, -3.440140, 0.000000, 430.000000, 240.500000, 0.000000, 0.000000, 0.000000, 1.000000, 0.000000]
