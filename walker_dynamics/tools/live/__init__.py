"""live: the tools that run against a live ROS graph: ``replay`` (a bag published with its timing and
/clock) and ``compare`` (a bag replayed into a live model_node, compared tick for tick with offline, its
tables in ``compare_tables``)."""
