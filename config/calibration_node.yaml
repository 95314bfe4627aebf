# ROS 2 parameters of calibration_node: CalibrationNodeConfig (nodes/calibration_node.py) and
# CalibrationConfig (core/calibration.py). `wing-inspect calibrate --params` reads the same section.
/**:
  ros__parameters:
    mode: load
    camera_info_url: ''
    follow_images: true
    views_needed: 15
    min_view_distance: 0.12
    max_views: 40
    output_dir: ''
    force: false
    frame_id: ''
    queue_size: 2
    board_cols: 9
    board_rows: 6
    square_size_m: 0.022
    model: plumb_bob
    detector: auto
    max_rms_px: 0.5
    min_coverage: 0.5
    min_views: 3
    outlier_factor: 2.5
    camera_name: camera
    workers: 2
    image_transport: auto
    input_depth: 50
