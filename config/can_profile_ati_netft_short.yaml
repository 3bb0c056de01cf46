# ATI Net F/T built-in CAN interface, "short" (16-bit) data format, polled.
#
# Source: ATI Net F/T Installation and Operation Manual, document 9620-05-Net FT-11, section 15 (CAN bus),
# Table 15.2 "Request Short Data" (checked with the `search` tool on yumpu.com/en/document/view/54843814/
# network-force-torque-sensor-system/90): a 1-byte request 0x02 to the base address (an ongoing
# transmission is terminated); replies base+5 = Fx, Tx, Fy, Ty and base+6 = Fz, Tz, system status,
# sample number, each a 16-bit INT; little-endian two's complement (manual, CAN section / anchors.md).
# Table 15.3: 0x04 to the base address biases the sensor (not used: walker_dynamics tares in software).
# Scaling: counts / counts-per-unit, read from the box (TCP READCALINFO: countsPerForce, countsPerTorque;
# unit codes 2 = N, 3 = N*m, ATI Axia manual 9610-05-Ethernet Axia-09 section 10.5). The numbers below are
# PLACEHOLDERS giving 0.02 N / 0.001 N*m steps (+-655 N, +-32.7 N*m): replace them with the box's values.
# Status: the 16-bit status is the upper half of the 32-bit status code (9610-05-Ethernet Axia-09
# Table 4.7): bit 30 "F/T out of range / saturated" -> 0x4000 here, bit 31 "error" -> 0x8000 here.
#
# IDs are offsets from the base address set by the box's DIP switches (<handle>.base_id); a sensor uses
# base .. base+6, so two boxes need base addresses at least 8 apart.
name: ati_netft_can_short
source: ATI Net F/T manual 9620-05-Net FT-11 section 15, Table 15.2 (Request Short Data)
mode: poll
rate_hz: 1000.0          # poll rate, Hz (driver sends the request at this rate)
bitrate: 1000000
constants:
  counts_per_force: 50.0      # counts per N (placeholder, READCALINFO countsPerForce)
  counts_per_torque: 1000.0   # counts per N*m (placeholder, READCALINFO countsPerTorque)
frames:                  # reply order; the last frame closes a sample
  - offset: 5
    dlc: 8
    signals:
      - {name: Fx, start: 0, type: int16, byte_order: little_endian, divisor: counts_per_force}
      - {name: Tx, start: 2, type: int16, byte_order: little_endian, divisor: counts_per_torque}
      - {name: Fy, start: 4, type: int16, byte_order: little_endian, divisor: counts_per_force}
      - {name: Ty, start: 6, type: int16, byte_order: little_endian, divisor: counts_per_torque}
  - offset: 6
    dlc: 8
    signals:
      - {name: Fz, start: 0, type: int16, byte_order: little_endian, divisor: counts_per_force}
      - {name: Tz, start: 2, type: int16, byte_order: little_endian, divisor: counts_per_torque}
      - {name: status, start: 4, type: uint16, byte_order: little_endian}
      - {name: sample, start: 6, type: uint16, byte_order: little_endian}
axes: [Fx, Fy, Fz, Tx, Ty, Tz]
status: {signal: status, overload_mask: 0x4000, error_mask: 0x8000}
sample_counter: {signal: sample, modulus: 65536}
commands:
  request: {offset: 0, data: [0x02]}
  bias: {offset: 0, data: [0x04]}
