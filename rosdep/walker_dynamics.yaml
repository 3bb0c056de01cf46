# rosdep keys of walker_dynamics's run-time imports that the upstream rosdep database lacks (the
# README's "With a ROS 2 installation" adds this file to rosdep's sources). Each installs from PyPI.
python3-mcap-pip:
  debian:
    pip:
      packages: [mcap]
  ubuntu:
    pip:
      packages: [mcap]
python3-zstandard-pip:
  debian:
    pip:
      packages: [zstandard]
  ubuntu:
    pip:
      packages: [zstandard]
python3-dask-distributed-pip:
  debian:
    pip:
      packages: [distributed]
  ubuntu:
    pip:
      packages: [distributed]
