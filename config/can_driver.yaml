# ROS 2 parameters of the CAN load-cell driver and the load-cell emulator (docs/can_driver.md).
# Default set-up: both on python-can's in-process `virtual` bus `walker_can`, SRI M8123B2 profile,
# left board at base 0 (factory IDs 0x80, 0x291..0x293), right board at base 16 = 0x10 (0x90, 0x2A1..0x2A3).
# For the ATI Net F/T profile use e.g. base_id 32 (0x20) and 48 (0x30): a sensor uses base..base+6.
can_driver_node:
  ros__parameters:
    interface: virtual           # python-can interface: virtual | socketcan | pcan | ...
    channel: walker_can
    bitrate: 1000000             # bit/s (SRI M8123B2 and ATI Net F/T default: 1 Mbit/s)
    profile: can_profile_sri_m8123b2.yaml    # or can_profile_ati_netft_short.yaml
    log_file: ''                 # a python-can log (.asc/.blf/.log) replaces the live bus when set
    log_realtime: true
    rate_hz: 0.0                 # poll rate of polled profiles, Hz; 0 = the profile's rate
    timeout: 0.5                 # s without a valid sample -> ERROR on /diagnostics
    tare_samples: 100
    tare_on_start: false         # no silent auto-bias
    publish_period: 0.002        # s
    diagnostics_period: 0.25     # s
    reopen_backoff_min: 0.1      # s
    reopen_backoff_max: 2.0      # s
    left:
      enabled: true
      base_id: 0                 # 0x000
      frame_id: left_load_cell
      topic: /walker/left_handle/wrench
      sign: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      axis_map: [0, 1, 2, 3, 4, 5]
      bias: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    right:
      enabled: true
      base_id: 16                # 0x010
      frame_id: right_load_cell
      topic: /walker/right_handle/wrench
      sign: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
      axis_map: [0, 1, 2, 3, 4, 5]
      bias: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]

loadcell_emulator:
  ros__parameters:
    interface: virtual
    channel: walker_can
    bitrate: 1000000
    profile: can_profile_sri_m8123b2.yaml
    scenario: scenarios/demo.yaml
    rate_hz: 0.0                 # Hz; 0 = the scenario's rate_hz
    noise: true
    faults: true
    loop: false
    left:
      base_id: 0
    right:
      base_id: 16
