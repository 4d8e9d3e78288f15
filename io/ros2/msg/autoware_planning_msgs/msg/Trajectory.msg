std_msgs/Header header
autoware_planning_msgs/TrajectoryPoint[] points
