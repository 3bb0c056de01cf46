"""walker_dynamics: constrained planar dynamics of an assistive rolling walker.

The folders are the layers, every import pointing down:

- ``kernels``: the switch between compiled and interpreted kernels (``jit``) and their cache, below all;
- ``model``: the physics core (params, terms, contacts, linalg, integrator, frames), no ROS, no CAN;
- ``engine``: the runner's input and timing rules and the whole-bag loop, on top of the model (no ROS);
- ``can``: the CAN layer (profiles, decoding as a pure function of frames, receiver, device), no ROS;
- ``bags``: rosbag2 reading and writing, the CDR fast paths, bulk codecs (no ROS graph), and the demo's recorder node;
- ``interface``: what nodes and tools share: topic names, message encoders and definitions, parameter specs;
- ``nodes``: the ROS shell (model_node, can_driver_node, loadcell_emulator, node_main);
- ``tools``: the command-line tools (offline, replay, demo, simulate, plots);
- small shared helpers: ``parameters`` (handle names, the parameter error), ``scenario``, ``exit_codes``,
  ``progress``, ``processes``, ``optional``.
"""
