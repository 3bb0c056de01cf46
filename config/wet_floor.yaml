# Overlay for config/walker.yaml: the same walker on a polished or wet floor (low lateral grip).
# Load it after walker.yaml (ROS: a second --params-file; offline/simulate: a second --params).
# Why the demo uses it: with the handles h = 0.85 m high and a 0.52 m track, a sideways shove at the
# handles tips the walker once F·h > N·L/2, i.e. before the wheels can slide whenever
# mu_n > L/(2h) = 0.31. On a grippy floor (mu_n = 0.6) the walker lifts a wheel first; only a
# slippery floor lets the demo show the wheels sliding.
model_node:
  ros__parameters:
    model:
      mu_n: 0.15
