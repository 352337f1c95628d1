# Defaults of stfm_ros matcher_node (the same values as stfm_ros/parameters.py, checked by a test).
# ros2 run stfm_ros matcher_node --ros-args --params-file config/matcher.yaml
/**:
  ros__parameters:
    mode: student              # student (RGB) | teacher (RGB-D, subscribes depth0/depth1) | frontend; read-only
    weights: ""                # checkpoint path; "" = the embedded weights for `mode`; sift = OpenCV SIFT
    match_threshold: 0.2       # theta_c in [0, 1]
    window_size: 5             # odd, 3..9
    border_rm: 2
    max_matches: 0             # 0 = all
    resize_long_side: 320      # 0 = input size (a multiple of 8)
    ransac_threshold_px: 1.0   # student/teacher pose
    ransac_confidence: 0.99999 # student/teacher pose
    min_inliers: 15            # student/teacher pose
    sync_slop: 0.02            # seconds
    sync_queue_size: 10
    qos: sensor_data           # sensor_data | reliable; read-only
    device: cpu                # cpu | cuda
    threads: 0                 # CPU threads of torch and OpenCV, 0 = their defaults; read-only
    publish_debug_image: true
    diagnostics_period: 1.0    # seconds; read-only
    # mode frontend (stfm_core.frontend.FrontEndConfig; applied from the next frame when changed)
    frontend_depth: false      # also subscribe depth (metric poses); read-only
    odom_frame: odom           # frame_id of odometry: the first frame's camera
    frontend_min_matches: 15
    frontend_min_inliers: 40
    frontend_min_parallax_px: 8.0
    frontend_ransac_px: 1.0
    frontend_pnp_ransac_px: 2.0
    frontend_ransac_confidence: 0.999
    frontend_min_pnp_points: 12
    frontend_keyframe_min_overlap: 0.6
    frontend_keyframe_min_inliers: 80
    frontend_keyframe_max_parallax_px: 40.0
    frontend_same_point_px: 0.5
    frontend_carry_radius_px: 4.0
    frontend_min_triangulation_deg: 1.0
