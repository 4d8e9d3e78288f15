"""tiwm.io.ros2: ROS 2 over Zenoh, as rmw_zenoh puts it on the wire, for Autoware's topics.

msg/         the .msg definitions of every message used (Autoware's autoware_msgs 1.12, ROS 2 Jazzy's
             common_interfaces, rcl_interfaces and unique_identifier_msgs; Apache-2.0, as shipped)
types.py     those definitions registered with rosbags: CDR (de)serialization and RIHS01 type hashes
rmw_zenoh.py rmw_zenoh's data keys, attachments, liveliness tokens and GIDs; a node, publishers and
             subscribers that speak them
autoware.py  Autoware's objects, odometry, route and Lanelet2 map to our scene and map; our plan to
             an Autoware Trajectory
"""
