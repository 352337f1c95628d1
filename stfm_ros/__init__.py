"""stfm_ros: the ROS 2 side of stfm (node, message conversions, the shared matching pipeline).

Modules: conversions (messages <-> numpy), sync (approximate-time pairing, latest-only slot),
pipeline (messages -> matches -> pose, no node state), messages (records -> ROS messages),
monitor / problems (diagnostics), parameters (the node's parameter table), matcher_node.
"""
