"""stfm_ros: the ROS 2 side of stfm (node, bag replay, message conversions, the shared pipelines).

Modules: conversions (messages <-> numpy), sync (approximate-time sync, latest-only slot), pairing
(messages -> pairs / frames with camera_info by stamp, for node and replay), pipeline (messages ->
matches -> pose, no node state), frontend_pipeline (one camera -> tracks and odometry), frames (REP 103
/ 105 frames and /tf), matchers (loads the matcher for node and replay alike), messages (records -> ROS
messages), monitor / problems (diagnostics), parameters (the node's parameter table), qos (input QoS),
node_base / pair_node / frontend_node (the nodes) and matcher_node (their executable), replay (bags in,
bags out, no DDS), bag_render (a synthetic sample bag), demo (the main job).
"""
