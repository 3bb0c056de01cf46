"""offline: the model over whole bags, deterministically (``offline``, ``offline_run``), many bags on a
backend (``batch``, ``backends``) with a fleet report (``report``), the inputs (``wrench_input``,
``odometry_input``), the outputs (``ticks``, ``table_csv``, ``output_bag``, ``output_dir``, ``events``,
``lookahead_replay``, ``plots``) and the kernel build step (``compile_kernels``)."""
