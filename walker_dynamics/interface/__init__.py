"""The interface the ROS shell and the tools share: topic names and the translation between messages and
the engine (``messages``, ``lookahead_messages``), rclpy's message definitions (``message_definitions``)
and the parameter specs of the nodes (``model_parameters``, ``can_parameters``). It imports no node and no
tool, so ``offline`` never goes through nodes/."""
