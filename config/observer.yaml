# Overlay for config/walker.yaml: the observer on the walker's wheel odometry, adapting the floor's rolling
# resistance and the frame's mass online (docs/model_node.md, "Observer"). Load it after walker.yaml (ROS: a
# second --params-file; offline: a second --params, or --observer TOPIC --adapt mu,m1 instead).
# The topic is nav_msgs/Odometry, odom -> base_link (REP 103/105); its covariances weigh each measurement.
model_node:
  ros__parameters:
    observer:
      odom_topic: /walker/wheel_odom
      adapt: "mu,m1"
      estimate_file: walker_estimate.yaml    # ~/save_estimate writes the estimates here (an overlay like this one)
