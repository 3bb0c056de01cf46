"""demo: the whole chain without hardware in one command (``demo``, its processes and recording in
``demo_chain``) and the model alone on a scenario file (``simulate``)."""
