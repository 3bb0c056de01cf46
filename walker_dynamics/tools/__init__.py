"""The command-line tools: offline batch runs and their plots, bag replay, the hardware-free demo, and
the model alone on a scenario (simulate)."""
