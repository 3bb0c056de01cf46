"""walker_dynamics: constrained planar dynamics of an assistive rolling walker.

Subpackages: ``model`` (the ROS-free physics core) and ``can`` (ROS-free load-cell frame decoding);
the ``*_node`` modules and tools are thin ROS 2 shells around them.
"""
