# The README demo: a user pushes, turns both ways, shoves the walker sideways, leans on one handle
# and lets go. Wrenches on the walker per handle, [Fx, Fy, Fz, Tx, Ty, Tz] in N and N*m, frame-1 axes
# (x right, y forward, z up) = load-cell axes with the identity mounting. Hands resting on the
# handles press down (Fz < 0).
description: push forward, turn left, turn right, lateral shove, lean, release
rate_hz: 1000
noise: {force: 0.3, torque: 0.01, seed: 7}
segments:
  - {label: rest,        until: 1.0,  ramp: 0.0, left: [0, 0, -5, 0, 0, 0],    right: [0, 0, -5, 0, 0, 0]}
  - {label: push,        until: 4.0,  ramp: 0.5, left: [0, 12, -20, 0, 0, 0],  right: [0, 12, -20, 0, 0, 0]}
  - {label: turn left,   until: 6.5,  ramp: 0.5, left: [0, 4, -20, 0, 0, 0],   right: [0, 14, -20, 0, 0, 0]}
  - {label: turn right,  until: 9.0,  ramp: 0.5, left: [0, 14, -20, 0, 0, 0],  right: [0, 4, -20, 0, 0, 0]}
  - {label: straight,    until: 10.5, ramp: 0.5, left: [0, 6, -20, 0, 0, 0],   right: [0, 6, -20, 0, 0, 0]}
  - {label: shove right, until: 12.0, ramp: 0.2, left: [35, 0, -10, 0, 0, 0],  right: [35, 0, -10, 0, 0, 0]}
  - {label: release,     until: 13.5, ramp: 0.2, left: [0, 0, 0, 0, 0, 0],     right: [0, 0, 0, 0, 0, 0]}
  - {label: lean left,   until: 15.5, ramp: 0.5, left: [-40, 0, -300, 0, 0, 0], right: [0, 0, 0, 0, 0, 0]}
  - {label: release,     until: 17.0, ramp: 0.3, left: [0, 0, 0, 0, 0, 0],     right: [0, 0, 0, 0, 0, 0]}
faults: []
