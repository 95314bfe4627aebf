# ROS 2 parameters of inspection_node: InspectionNodeConfig, InspectionConfig, MeshConfig, DeviationConfig (nodes/inspection_node.py; core/inspection.py, core/surface.py, core/deviation.py).
/**:
  ros__parameters:
    output_dir: inspection
    settle_s: 5.0
    marker_faces: 40000
    report_at_shutdown: true
    frame_id: aircraft
    upstream_dirs: []
    reference_path: ''
    reference_transform: []
    aircraft_id: aircraft
    heatmap_limit_mm: 4.0
    render_width: 640
    poisson_depth: 9
    poisson_scale: 1.1
    density_quantile: 0.03
    max_gap_voxels: 4.0
    min_points: 500
    normal_neighbors: 20
    tolerance_mm: 1.2
    noise_factor: 3.0
    min_area_mm2: 150.0
    min_vertices: 12
    min_compactness: 0.35
    smooth_iterations: 2
    edge_margin_mm: 10.0
    baseline_radius_mm: 80.0
    baseline_passes: 1
    local_noise_radius_mm: 80.0
    local_noise_rings: 4
    support_radius_mm: 5.0
    min_support: 4
    measured_confidence: 0.3
    min_measured: 3
    measured_only: true
    icp_max_mm: 15.0
    min_overlap: 0.5
    alignment: auto
    with_scale: true
    color_tolerance: 25.0
    # detectability map (core/detectability.py)
    cell_mm: 40.0
    radii_mm: [20.0, 35.0]
    reach_mm: 4.0
    min_assessed_share: 0.6
    noise_margin: 2.0
    depth_recovery: 0.8
    levels_mm: [2.0, 3.0, 5.0]
