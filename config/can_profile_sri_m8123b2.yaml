# SRI M8123B2 6-axis load-cell interface (Sunrise Instruments), streaming float32 profile.
#
# Source: eladsimantov/OSL-Control src/adapters/loadcell.py (class SRILoadCell_M8123B2, which cites the
# SRI M8123B2 manual): CAN 2.0A, 1 Mbit/s; send 0x02 to ID 0x80 to start continuous output, 0x00 to stop;
# replies 0x291 (Fx, Fy), 0x292 (Fz, Mx), 0x293 (My, Mz), each two little-endian IEEE-754 float32, already
# decoupled by the board's factory matrix, in N and N*m. Checked with the `search` tool against that file
# (the SRI manual itself was not found in the public sources searched).
#
# All IDs are offsets from the board's base ID (walker_dynamics parameter <handle>.base_id). Base 0 is the
# factory set (0x80, 0x291..0x293). A second board on the same bus needs other IDs (reconfigured board or a
# gateway); e.g. base 0x10 -> command 0x90, data 0x2A1..0x2A3. The driver rejects overlapping ID sets.
name: sri_m8123b2
source: eladsimantov/OSL-Control src/adapters/loadcell.py (cites the SRI M8123B2 manual)
mode: stream
rate_hz: 1000.0          # board output rate, Hz (the emulator's default; not needed by the driver)
bitrate: 1000000
dbc: can_profile_sri_m8123b2.dbc     # signal layout (cantools; SIG_VALTYPE_ marks float32)
frames:                  # sending order; the last frame closes a sample
  - {offset: 0x291, message: SRI_FxFy}
  - {offset: 0x292, message: SRI_FzMx}
  - {offset: 0x293, message: SRI_MyMz}
axes: [Fx, Fy, Fz, Mx, My, Mz]       # wrench order (Fx, Fy, Fz, Tx, Ty, Tz)
# No status field on the wire: values beyond full scale count as overload. Placeholder range for a
# handle load cell (N, N*m): set it to the rated range of the sensor actually fitted.
full_scale: [1000.0, 1000.0, 2000.0, 60.0, 60.0, 60.0]
commands:
  start: {offset: 0x80, data: [0x02]}
  stop: {offset: 0x80, data: [0x00]}
