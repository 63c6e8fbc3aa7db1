"""5th-degree polynomial joint trajectories with zero velocity and acceleration at both ends."""

from __future__ import annotations

import numpy as np


class QuinticTrajectory:
    """q(t) = q0 + (q1 − q0)·(10s³ − 15s⁴ + 6s⁵), s = t/T, held at q1 after T.

    The duration is the largest joint move over ``mean_speed`` (rad/s), as in the authors'
    trajectory generator; a zero move has zero duration.

    Args:
        q0: start positions (n,), rad.
        q1: goal positions (n,), rad.
        mean_speed: mean speed of the joint that moves most, rad/s.
        t0: start time, s.
    """

    def __init__(self, q0: np.ndarray, q1: np.ndarray, mean_speed: float, t0: float = 0.0) -> None:
        if mean_speed <= 0 or not np.isfinite(mean_speed):
            raise ValueError(f"mean speed must be positive and finite, got {mean_speed}")
        self.q0 = np.array(q0, dtype=float)
        self.q1 = np.array(q1, dtype=float)
        if self.q0.shape != self.q1.shape:
            raise ValueError(f"start has {self.q0.size} joints, goal has {self.q1.size}")
        self.t0 = t0
        self.duration = float(np.max(np.abs(self.q1 - self.q0), initial=0.0)) / mean_speed

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Desired (q, q̇, q̈) at time ``t`` s, each (n,)."""
        delta = self.q1 - self.q0
        if self.duration == 0.0 or t >= self.t0 + self.duration:
            return self.q1.copy(), np.zeros_like(delta), np.zeros_like(delta)
        s = max(t - self.t0, 0.0) / self.duration
        shape = 10 * s**3 - 15 * s**4 + 6 * s**5
        rate = (30 * s**2 - 60 * s**3 + 30 * s**4) / self.duration
        curvature = (60 * s - 180 * s**2 + 120 * s**3) / self.duration**2
        return self.q0 + delta * shape, delta * rate, delta * curvature
