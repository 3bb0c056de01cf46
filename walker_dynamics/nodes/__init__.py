"""The ROS shell: the nodes (model_node, can_driver_node, loadcell_emulator, the emulated driver) and their
one start-up/lifecycle path (``node_main``), on the shared ``interface``. Behaviour lives below, in the
engine, the model and the CAN layer."""
