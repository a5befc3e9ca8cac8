cam0:
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [-0.152, 0.061, 0.0006, -0.0004]
  distortion_model: radtan
  intrinsics: [452.0, 451.2, 321.3, 238.2]
  resolution: [640, 480]
  rostopic: /gelstereo/left/image_raw
cam1:
  T_cn_cnm1:
  - [0.9999791490373574, 0.0020943544945289903, 0.006108614390678361, -0.007999550449615199]
  - [-0.002116768645458706, 0.9999910430717461, 0.0036651148389520486, -2.2845585668863073e-05]
  - [-0.00610088362652161, -0.0036779689411888463, 0.9999746255597906, 0.00010895266530340786]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [-0.148, 0.057, -0.0003, 0.0005]
  distortion_model: radtan
  intrinsics: [449.6, 449.9, 317.8, 241.6]
  resolution: [640, 480]
  rostopic: /gelstereo/right/image_raw
