"""stfm_ros: the ROS 2 side of stfm (node, bag replay, message conversions, the shared pipelines).

Modules: conversions (messages <-> numpy), sync (approximate-time pairing, latest-only slot),
pipeline (messages -> matches -> pose, no node state), frontend_pipeline (one camera -> tracks and
odometry), matchers (loads the matcher for node and replay alike), messages (records -> ROS messages),
monitor / problems (diagnostics), parameters (the node's parameter table), matcher_node, replay
(bags in, bags out, no DDS), bag_render (a synthetic sample bag), demo (the main job).
"""
