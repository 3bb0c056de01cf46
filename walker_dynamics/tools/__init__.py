"""The command-line tools, one subpackage per job: ``offline`` (whole-bag runs, batches and their fleet
report, plots, the kernel build step), ``identify`` (fitting the parameters to bags), ``live`` (bag replay
and the comparison with a live model_node) and ``demo`` (the hardware-free demo and the model alone on a
scenario); ``parameter_docs`` writes the parameter tables of docs/. They reach the nodes only through
``interface`` (and, for ``live`` and ``demo``, by starting them as processes)."""
