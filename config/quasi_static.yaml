# Overlay for config/walker.yaml: the document's quasi-static normal forces (no load transfer from the
# bodies' inertia), the model as it was before z1/z2. The golden test output (test/data) uses it:
#   offline BAG --params config/walker.yaml config/wet_floor.yaml config/quasi_static.yaml
model_node:
  ros__parameters:
    model:
      z1: 0.0
      z2: 0.0
