# Parameters of the walker model and of model_node (a ROS 2 parameters file).
# The values under `model` are PLACEHOLDERS for a typical rollator-style walker: measure your own
# walker and override them. Units SI; positions in frame 1 (origin at the rear-axle midpoint,
# x along the axle to the right, y forward, z up).
model_node:
  ros__parameters:
    model:
      m1: 9.0        # kg, frame + rear wheels + electronics (body 1)
      u1: 0.0        # m, body-1 COM x in frame 1
      v1: 0.20       # m, body-1 COM y in frame 1
      I1: 0.82       # kg*m^2, body-1 yaw inertia about the rear-axle midpoint
      m2: 0.4        # kg, swivel caster (body 2)
      u2: 0.02       # m, caster COM along the trail arm (frame 2 x)
      v2: 0.0        # m, caster COM across the trail arm (frame 2 y)
      I2: 0.0015     # kg*m^2, caster yaw inertia about the swivel axis
      L: 0.52        # m, rear track (distance between the rear wheels)
      x_c: 0.0       # m, swivel axis x in frame 1
      y_c: 0.50      # m, swivel axis y in frame 1 (wheelbase)
      L_c: 0.04      # m, caster trail (swivel axis to wheel contact, horizontal)
      x_lc: 0.23     # m, load cells at (-x_lc, y_lc) left and (+x_lc, y_lc) right
      y_lc: 0.10     # m
      h: 0.85        # m, load-cell height above the ground
      g: 9.81        # m/s^2
      mu: 0.03       # rolling-resistance coefficient (all three wheels)
      mu_n: 0.6      # lateral (sideways sliding) friction coefficient
      k: 0.01        # N*m*s/rad, viscous damping of the caster swivel
      z1: 0.45       # m, body-1 COM height above the floor (load transfer; 0 with z2 = 0: quasi-static N)
      z2: 0.08       # m, caster COM height above the floor
    # model_node settings (see docs/model_node.md), next to the model's parameters above.
    rate_hz: 200.0             # Hz, tick and output rate, (0, 1000]
    substeps: 2                # model steps per tick: dt = 1/(rate_hz*substeps) = 2.5 ms
    max_catchup_ticks: 10      # a late tick integrates at most this many periods; older lag is dropped
    input_timeout: 0.2         # s, a handle silent longer is stale: ERROR, its wrench taken as zero
    max_force: 1500.0          # N, samples with a larger |F| are dropped as absurd
    max_torque: 300.0          # N*m, samples with a larger |T| are dropped as absurd
    resync_after: 3            # out-of-order samples in a row that re-anchor a handle's stamp order
    input_rate_hz: 0.0         # Hz, the load cells' nominal rate: stamp gaps count lost samples (0: unknown)
    input_delay: 0.0           # s, a period waits this long for late samples (replays = offline; 0: no added latency)
    left_handle:
      mounting_rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]   # row-major, cell axes -> frame 1
    right_handle:
      mounting_rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    initial_pose: {x_w: 0.0, y_w: 0.0, theta_w: 0.0}   # m, m, rad in the model's global frame 0
    odom_frame_id: odom
    base_frame_id: base_link
    pose_covariance_diagonal: [1.0e-3, 1.0e-3, 1.0e+6, 1.0e+6, 1.0e+6, 1.0e-2]    # x y z roll pitch yaw
    twist_covariance_diagonal: [1.0e-3, 1.0e-3, 1.0e+6, 1.0e+6, 1.0e+6, 1.0e-2]
    input_qos_depth: 50        # wrench subscriptions: best effort, keep last (50: 25 ms at 2 kHz, a look-ahead's pause)
    output_qos_depth: 10       # outputs: reliable, keep last
    diagnostics_period: 1.0    # s
