"""A stateful, vector-valued Butterworth low-pass, one sample at a time."""

from __future__ import annotations

import math

import numpy as np


class ButterworthLowpass:
    """Order-``order`` Butterworth low-pass over ``channels`` independent signals.

    Second-order sections (``scipy.signal.butter(..., output="sos")``) rather than a transfer
    function: at a 1 Hz cutoff and 250 Hz sampling the poles sit within 0.03 of z = 1, where the
    expanded polynomial's coefficients lose most of their significant digits; cascaded biquads keep
    the response exact to rounding.

    Args:
        cutoff_hz: -3 dB frequency, Hz (the paper says 1 Hz; the authors' code used 1 rad/s).
        sample_rate_hz: sampling rate, Hz.
        channels: number of signals filtered side by side.
        order: filter order (the paper uses 4).
    """

    def __init__(self, cutoff_hz: float, sample_rate_hz: float, channels: int, order: int = 4) -> None:
        if not 0.0 < cutoff_hz < sample_rate_hz / 2.0:
            raise ValueError(f"cutoff {cutoff_hz} Hz must be in (0, {sample_rate_hz / 2} Hz)")
        # Imported here, not at the top: scipy.signal takes ~0.7 s to import, and every process that reads
        # the deployment config (gateway, controller, reporter, supervisor) imports this module without
        # filtering anything; a restarted service is back that much sooner.
        from scipy import signal

        self.cutoff_hz = cutoff_hz
        self.sos = signal.butter(order, cutoff_hz, btype="low", fs=sample_rate_hz, output="sos")
        # (b0, b1, b2, a1, a2) per section, as Python floats (a0 is 1).
        self._sections = [(float(b0), float(b1), float(b2), float(a1), float(a2))
                          for b0, b1, b2, _, a1, a2 in self.sos]
        self.channels = channels
        self._zi_unit = signal.sosfilt_zi(self.sos)
        self.zi = np.zeros((self.sos.shape[0], 2, channels))

    def reset(self, value: np.ndarray | None = None) -> None:
        """Start from rest (zero) or from steady state at ``value`` (channels,)."""
        if value is None:
            self.zi = np.zeros((self.sos.shape[0], 2, self.channels))
        else:
            self.zi = self._zi_unit[:, :, np.newaxis] * np.asarray(value, dtype=float)[np.newaxis, np.newaxis, :]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Filter one sample (channels,) and return the output (channels,).

        scipy.signal.sosfilt's transposed direct form II, written out for one sample: the same operations in
        the same order, so the same digits (tests/test_estimators.py), without sosfilt's ~100 us of argument
        handling per call, which was the largest single cost of a lock-step simulate tick.
        """
        zi = self.zi
        y = np.asarray(x, dtype=float)
        for s, (b0, b1, b2, a1, a2) in enumerate(self._sections):
            out = b0 * y + zi[s, 0]
            zi[s, 0] = b1 * y - a1 * out + zi[s, 1]
            zi[s, 1] = b2 * y - a2 * out
            y = out
        return y


class WindowedSlope:
    """Velocity as the least-squares slope of the last ``window`` position samples.

    An unbiased average velocity over the window, delayed by half of it. With ±2 counts of encoder
    noise (σ ≈ 2.2 mrad) and 63 samples at 250 Hz its noise is ≈ 4 mrad/s, against ≈ 27 mrad/s
    for the SMO velocity at rest, whose sign() injection kicks it by h·α every sample.

    Args:
        window: samples in the fit (≥ 2).
        sample_period_s: sample period, s.
        channels: signals fitted side by side.
    """

    def __init__(self, window: int, sample_period_s: float, channels: int) -> None:
        if window < 2:
            raise ValueError(f"window must hold at least 2 samples, got {window}")
        centred = np.arange(window) - (window - 1) / 2.0
        self.weights = centred / (float(centred @ centred) * sample_period_s)
        self.buffer = np.zeros((window, channels))
        self.stamps = np.zeros(window)
        self.count = 0

    def reset(self) -> None:
        self.buffer[:] = 0.0
        self.stamps[:] = 0.0
        self.count = 0

    def __call__(self, x: np.ndarray, stamp_s: float | None = None) -> np.ndarray:
        """Add one sample (channels,); return the slope (channels,), zero until the window fills.

        With ``stamp_s`` the slope is fitted against the samples' own stamps: a gateway that is late by
        a tenth of its period on average (a loaded machine, a bus cycle that overran), or that drops a
        sample, would otherwise scale every velocity by the ratio of its true period to the nominal one.
        """
        # Shifted in place (numpy copies overlapping slices as memmove does): np.roll allocates twice a call.
        self.buffer[:-1] = self.buffer[1:]
        self.buffer[-1] = x
        self.stamps[:-1] = self.stamps[1:]
        self.stamps[-1] = math.nan if stamp_s is None else stamp_s
        self.count += 1
        if self.count < len(self.weights):
            return np.zeros(self.buffer.shape[1])
        if stamp_s is None:
            return self.weights @ self.buffer
        centred = self.stamps - self.stamps.mean()
        spread = float(centred @ centred)
        return centred @ self.buffer / spread if spread > 0 else np.zeros(self.buffer.shape[1])
