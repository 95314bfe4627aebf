# ROS 2 parameters of segmentation_node: SegmentationNodeConfig, SegmentationConfig (nodes/segmentation_node.py; core/segmentation.py).
/**:
  ros__parameters:
    publish_masked_image: true
    output_dir: ''
    overlay_every: 10
    model_path: ''
    score_threshold: 0.5
    mask_threshold: 0.5
    resize_long_edge: 0
    device: auto
    threads: 0
    image_transport: auto
    input_depth: 50
    queue_size: 16
    spool_mb: 4096.0
    spool_dir: ''
