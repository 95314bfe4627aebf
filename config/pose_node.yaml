# ROS 2 parameters of pose_node: PoseNodeConfig (nodes/pose_node.py) and PoseConfig (core/poses.py).
/**:
  ros__parameters:
    cameras:
    - drone1/camera
    - drone2/camera
    min_images: 6
    update_every: 4
    max_images: 5000
    settle_s: 5.0
    output_dir: ''
    frame_id: world
    pose_priors_file: ''
    refine_intrinsics: false
    min_num_matches: 15
    max_error_px: 2.0
    seed: 0
    num_threads: 1
    multiple_models: false
    mapper: auto
    global_from_images: 400
    latched_camera_info: true
