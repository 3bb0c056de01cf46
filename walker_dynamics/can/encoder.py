"""The inverse of the decoder: wrenches -> CAN frames as a sensor would send them (for the emulator).

Integer signals are rounded and clipped to their range, as a device's ADC/firmware would do.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .profile import SIGNAL_TYPES, Profile, SignalSpec

_INT_RANGES = {name: ((-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1) if code.islower()
                      else (0, (1 << (8 * size)) - 1))
               for name, (code, size, is_float) in SIGNAL_TYPES.items() if not is_float}


def encode_value(sig: SignalSpec, value: float) -> bytes:
    """Physical value -> raw bytes of one signal."""
    raw = (value - sig.offset) * sig.divisor / sig.scale
    if not sig.is_float:
        lo, hi = _INT_RANGES[sig.type]
        raw = int(round(min(max(raw, lo), hi)))      # clipped first: an overflow to +-inf saturates too
    return sig.codec.pack(raw)


class SensorEncoder:
    """Encodes samples of one sensor at ``base_id`` into the frames of its profile."""

    def __init__(self, profile: Profile, base_id: int) -> None:
        self.profile = profile
        self.base_id = base_id
        self._gauges_from_wrench = (None if profile.calibration is None
                                    else np.linalg.inv(np.asarray(profile.calibration, dtype=float)))

    def encode(self, wrench: Sequence[float], status: int = 0,
               sample_number: int = 0) -> list[tuple[int, bytes]]:
        """(Fx, Fy, Fz, Tx, Ty, Tz) in N, N·m -> [(can_id, payload), ...] in sending order."""
        axes = list(wrench) if self._gauges_from_wrench is None else list(self._gauges_from_wrench @ np.asarray(wrench))
        profile = self.profile
        values = dict(zip(profile.axes, axes))
        if profile.status_signal is not None:
            values[profile.status_signal] = status
        if profile.counter_signal is not None:
            values[profile.counter_signal] = sample_number % profile.counter_modulus
        frames = []
        for frame in profile.frames:
            payload = bytearray(frame.dlc)
            for sig in frame.signals:
                payload[sig.start:sig.end] = encode_value(sig, float(values.get(sig.name, 0.0)))
            frames.append((self.base_id + frame.offset, bytes(payload)))
        return frames
