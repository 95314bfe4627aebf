# ROS 2 parameters of dense_node: DenseNodeConfig, DenseConfig (nodes/dense_node.py; core/dense.py).
dense_node:
  ros__parameters:
    cameras:
    - drone1/camera
    - drone2/camera
    keyframe_angle_deg: 4.0
    keyframe_distance: 0.05
    max_keyframes: 120
    buffer_images: 150
    settle_s: 3.0
    repose_distance: 0.001
    repose_angle_deg: 0.1
    repose_recompute_factor: 3.0
    output_dir: ''
    frame_id: world
    use_masks: true
    max_image_size: 1280
    num_sources: 6
    min_sources: 2
    min_angle_deg: 2.0
    max_angle_deg: 40.0
    best_angle_deg: 10.0
    depth_samples: 48
    levels: 2
    refine_radius: 3
    slanted_sweeps: false
    refine_iters: 1
    propagation_iters: 0
    window: 7
    min_ncc: 0.5
    min_texture: 1.0
    min_detail_snr: 2.5
    fill_radius_px: 32
    min_consistent: 3
    cross_view: false
    check_views: 6
    geo_px: 1.0
    geo_rel_depth: 0.01
    voxel_m: 0.0
    mask_erode_px: 2
    min_views: 3
    outlier_neighbors: 6
    min_mask_pixels: 400
    depth_margin: 0.15
    device: auto
    threads: 0
