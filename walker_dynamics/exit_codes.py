"""Exit codes shared by every executable of the package."""

EXIT_OK = 0
"""done (the nodes also exit 0 after Ctrl-C or SIGTERM, as ROS nodes do)."""

EXIT_FAILED = 1
"""the work could not be done (e.g. a bag that cannot be read)."""
EXIT_INVALID = 2
"""an invalid parameter, parameter file or command-line option; the message names it."""
EXIT_INTERRUPTED = 130
"""stopped by Ctrl-C (128 + SIGINT) in the command-line tools (nodes exit 0, as ROS nodes do)."""
