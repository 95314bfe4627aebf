# ROS 2 parameters of feature_node: FeatureNodeConfig (nodes/feature_node.py), FeatureConfig (core/features.py) and StreamPairConfig (core/pairs.py).
/**:
  ros__parameters:
    use_mask: false
    mask_wait_s: 1.0
    image_id_prefix: ''
    output_dir: ''
    cameras: []
    extractor: aliked
    matcher: lightglue
    max_keypoints: 2048
    resize_long_edge: 1024
    detection_threshold: 0.01
    keypoint_threshold: 0.02
    nn_threshold: 0.5
    ratio_test: 0.0
    superpoint_weights: ''
    lightglue_threshold: 0.1
    aliked_sparse_maps: true
    lightglue_sdpa_cross: true
    lightglue_precision: auto
    min_local_contrast: 2.0
    device: auto
    refine_keypoints: true
    refine_half_window: 12
    refine_min_ncc: 0.7
    consistency_px: 4.0
    verify_px: 0.0
    window: 2
    retrieval_k: 1
    cache_size: 40
    image_transport: auto
    input_depth: 50
    latched_camera_info: true
    queue_size: 16
    spool_mb: 4096.0
    spool_dir: ''
