# Defaults of stfm_ros matcher_node (the same values as stfm_ros/parameters.py, checked by a test).
# ros2 run stfm_ros matcher_node --ros-args --params-file config/matcher.yaml
/**:
  ros__parameters:
    mode: student              # student (RGB) | teacher (RGB-D, subscribes depth0/depth1); read-only
    weights: ""                # checkpoint path; "" = the embedded weights for `mode`
    match_threshold: 0.2       # theta_c in [0, 1]
    window_size: 5             # odd, 3..9
    border_rm: 2
    max_matches: 0             # 0 = all
    resize_long_side: 320      # 0 = input size (a multiple of 8)
    ransac_threshold_px: 1.0
    ransac_confidence: 0.99999
    min_inliers: 15
    sync_slop: 0.02            # seconds
    sync_queue_size: 10
    qos: sensor_data           # sensor_data | reliable; read-only
    device: cpu                # cpu | cuda
    publish_debug_image: true
    diagnostics_period: 1.0    # seconds; read-only
