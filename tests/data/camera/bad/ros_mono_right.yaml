image_width: 640
image_height: 480
camera_name: gelstereo_tip_right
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
  data: [1.000000, 0.000000, 0.000000, 0.000000, 1.000000, 0.000000, 0.000000, 0.000000, 1.000000]
projection_matrix:
  rows: 3
  cols: 4
  data: [444.917480, 0.000000, 317.120117, 0.000000, 0.000000, 445.566040, 241.218994, 0.000000, 0.000000, 0.000000, 1.000000, 0.000000]
