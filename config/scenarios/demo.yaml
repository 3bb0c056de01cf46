# The README demo, at walking pace: a user pushes off, walks, turns left and right, brakes, shoves
# the walker sideways, leans on one handle and lets go. Run it with the wet-floor overlay
# (config/wet_floor.yaml): on a grippy floor the sideways shove would tip the walker, not slide it.
# Wrenches on the walker per handle, [Fx, Fy, Fz, Tx, Ty, Tz] in N and N*m, frame-1 axes (x right,
# y forward, z up) = load-cell axes with the identity mounting. Resting hands press down (Fz < 0);
# about 2 N forward per hand balances the rolling resistance.
description: push off, walk, turn left, turn right, brake, sideways shove, lean, release
rate_hz: 1000
noise: {force: 0.3, torque: 0.01, seed: 7}
segments:
  - {label: rest,        until: 1.0,  ramp: 0.0, left: [0, 0, -10, 0, 0, 0],    right: [0, 0, -10, 0, 0, 0]}
  - {label: push off,    until: 2.2,  ramp: 0.3, left: [0, 6, -20, 0, 0, 0],    right: [0, 6, -20, 0, 0, 0]}
  - {label: walk,        until: 3.5,  ramp: 0.3, left: [0, 2, -20, 0, 0, 0],    right: [0, 2, -20, 0, 0, 0]}
  - {label: turn left,   until: 5.5,  ramp: 0.4, left: [0, 0.5, -20, 0, 0, 0],  right: [0, 4, -20, 0, 0, 0]}
  - {label: turn right,  until: 7.5,  ramp: 0.4, left: [0, 4, -20, 0, 0, 0],    right: [0, 0.5, -20, 0, 0, 0]}
  - {label: walk,        until: 8.5,  ramp: 0.4, left: [0, 2, -20, 0, 0, 0],    right: [0, 2, -20, 0, 0, 0]}
  - {label: brake,       until: 9.3,  ramp: 0.2, left: [0, -4, -20, 0, 0, 0],   right: [0, -4, -20, 0, 0, 0]}
  - {label: hands rest,  until: 10.5, ramp: 0.2, left: [0, 0, -10, 0, 0, 0],    right: [0, 0, -10, 0, 0, 0]}
  - {label: shove right, until: 12.0, ramp: 0.3, left: [13, 0, -40, 0, 0, 0],   right: [13, 0, -40, 0, 0, 0]}
  - {label: release,     until: 13.0, ramp: 0.2, left: [0, 0, -10, 0, 0, 0],    right: [0, 0, -10, 0, 0, 0]}
  - {label: lean left,   until: 14.4, ramp: 0.4, left: [-25, 0, -350, 0, 0, 0], right: [0, 0, 0, 0, 0, 0]}
  - {label: let go,      until: 16.0, ramp: 0.3, left: [0, 0, 0, 0, 0, 0],      right: [0, 0, 0, 0, 0, 0]}
faults: []
