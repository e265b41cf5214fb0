# Example camera intrinsics in the ROS camera_info YAML layout (what ROS camera_calibration and
# `camera_info_manager` write), distortion model plumb_bob (OpenCV's 5 coefficients k1 k2 p1 p2 k3).
# Copy to /etc/planecal/camera.yaml and replace every number with your camera's calibration AT THE
# SIZE planecal.toml asks for ([camera] width_px/height_px): intrinsics scale with the image size.
# rational_polynomial (8 coefficients) and equidistant (fisheye, 4 coefficients) are read too.
# Pixel coordinates: (0, 0) is the centre of the top-left pixel, as in OpenCV.
image_width: 1920
image_height: 1200
camera_name: front_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [1387.52, 0.0, 962.31, 0.0, 1386.94, 598.77, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.3121, 0.1093, 0.00041, -0.00027, -0.0176]
# Monocular camera: no rectification.
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [1387.52, 0.0, 962.31, 0.0, 0.0, 1386.94, 598.77, 0.0, 0.0, 0.0, 1.0, 0.0]
