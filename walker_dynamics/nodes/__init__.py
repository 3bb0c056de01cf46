"""The ROS shell: the nodes (model_node, can_driver_node, loadcell_emulator, the emulated driver), their
one start-up/lifecycle path (``node_main``) and the translation between messages and the engine
(``messages``). Behaviour lives below, in the engine, the model and the CAN layer."""
