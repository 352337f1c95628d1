# Defaults of stfm_ros matcher_node, written from the table in stfm_ros/parameters.py by
#   python -m stfm_ros.parameters > config/matcher.yaml
# (a test checks that this file is what that prints; what each one does: matcher_node --help).
# ros2 run stfm_ros matcher_node --ros-args --params-file config/matcher.yaml
/**:
  ros__parameters:
    mode: student  # [student|teacher|frontend], read-only
    weights: ''
    match_threshold: 0.2  # [0..1]
    window_size: 5  # [3..9, step 2]
    border_rm: 2  # [0..16]
    max_matches: 0  # [0..1000000], 0 = all
    resize_long_side: 0  # [0..2048], 0 = no long-side cap
    max_pixels: 307200  # [0..4194304], 0 = no pixel cap
    precision: fp32  # [fp32|bf16]
    refine: ncc  # [ncc|corners|off]
    search_below: 0.1  # [0..1]
    threads: 0  # [0..256], read-only
    ransac_threshold_px: 1.0  # [0.05..50]
    ransac_confidence: 0.99999  # [0.5..1]
    min_inliers: 15  # [5..100000]
    refined_only_share: 0.3  # [0..1]
    sync_slop: 0.02  # [0..1]
    sync_queue_size: 60  # [1..1000]
    camera_info_wait: 0.5  # [0..10]
    qos: reliable  # [reliable|sensor_data], read-only
    device: cpu  # [cpu|cuda]
    publish_debug_image: true
    diagnostics_period: 1.0  # [0.05..60], read-only
    frontend_depth: false  # read-only
    odom_frame: stfm_odom
    base_frame: ''
    camera_extrinsic: 0 0 0 -0.5 0.5 -0.5 0.5
    keyframe_frame: stfm_keyframe
    publish_tf: true
    frontend_min_matches: 15  # [5..100000]
    frontend_min_inliers: 40  # [0..100000]
    frontend_min_parallax_px: 8.0  # [0..1000]
    frontend_max_direction_std_deg: 1.5  # [0..90]
    frontend_ransac_px: 1.0  # [0.05..50]
    frontend_pnp_ransac_px: 2.0  # [0.05..50]
    frontend_ransac_confidence: 0.999  # [0.5..1]
    frontend_min_pnp_points: 12  # [6..100000]
    frontend_refined_only_share: 0.3  # [0..1]
    frontend_keyframe_min_overlap: 0.6  # [0..1]
    frontend_keyframe_min_inliers: 80  # [0..100000]
    frontend_keyframe_max_parallax_px: 40.0  # [0..5000]
    frontend_same_point_px: 0.5  # [0..64]
    frontend_carry_radius_px: 4.0  # [0..64]
    frontend_min_triangulation_deg: 1.0  # [0..90]
