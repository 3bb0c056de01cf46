"""The kernel layer below model, engine and bags: ``jit``, the one switch between numba-compiled and
interpreted kernels, and their cache."""
