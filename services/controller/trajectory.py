"""5th-degree polynomial joint trajectories with zero velocity and acceleration at both ends.

On the arm's configuration space: the move is the tangent ``Δ = robot.difference(q0, q1)`` (a continuous
joint goes the short way round), and q(t) = ``robot.integrate(q0, Δ·shape(t))``, which on an arm without
continuous joints is q0 + Δ·shape(t), digit for digit.
"""

from __future__ import annotations

import numpy as np

from armscale.shared.profiles import EFFORT_SHARE, VELOCITY_SHARE
from armscale.shared.robot_model import RobotModel

PEAK_SPEED_RATIO = 1.875
"""A quintic's peak speed over its mean speed (at s = ½: 30/16)."""
EFFORT_SAMPLES = 21
"""Points along the path at which the reference's torque is checked."""


class QuinticTrajectory:
    """q(t) = q0 ⊕ Δ·(10s³ − 15s⁴ + 6s⁵), s = t/T, held at q1 after T.

    The duration is the largest joint move over ``mean_speed`` (rad/s), as in the authors'
    trajectory generator, or ``min_duration`` if that is longer; a zero move has zero duration.

    Args:
        q0: start positions (n,), rad.
        q1: goal positions (n,), rad.
        mean_speed: mean speed of the joint that moves most, rad/s.
        t0: start time, s.
        robot: the arm, whose ``difference``/``integrate`` the path follows; None: plain vector arithmetic.
        min_duration: the shortest duration allowed, s (e.g. :func:`limited_duration`).
    """

    def __init__(
        self, q0: np.ndarray, q1: np.ndarray, mean_speed: float, t0: float = 0.0,
        robot: RobotModel | None = None, min_duration: float = 0.0,
    ) -> None:
        if mean_speed <= 0 or not np.isfinite(mean_speed):
            raise ValueError(f"mean speed must be positive and finite, got {mean_speed}")
        self.q0 = np.array(q0, dtype=float)
        self.q1 = np.array(q1, dtype=float)
        if self.q0.shape != self.q1.shape:
            raise ValueError(f"start has {self.q0.size} joints, goal has {self.q1.size}")
        self.robot = robot
        self.delta = self.q1 - self.q0 if robot is None else robot.difference(self.q0, self.q1)
        self.t0 = t0
        self.duration = float(np.max(np.abs(self.delta), initial=0.0)) / mean_speed
        if self.duration > 0.0:
            self.duration = max(self.duration, min_duration)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Desired (q, q̇, q̈) at time ``t`` s, each (n,)."""
        delta = self.delta
        if self.duration == 0.0 or t >= self.t0 + self.duration:
            return self.q1.copy(), np.zeros_like(delta), np.zeros_like(delta)
        s = max(t - self.t0, 0.0) / self.duration
        shape = 10 * s**3 - 15 * s**4 + 6 * s**5
        rate = (30 * s**2 - 60 * s**3 + 30 * s**4) / self.duration
        curvature = (60 * s - 180 * s**2 + 120 * s**3) / self.duration**2
        q = self.q0 + delta * shape if self.robot is None else self.robot.integrate(self.q0, delta * shape)
        return q, delta * rate, delta * curvature


def limited_duration(
    robot: RobotModel, q0: np.ndarray, q1: np.ndarray, mean_speed: float, payload_torque: np.ndarray | None = None
) -> float:
    """The shortest quintic from ``q0`` to ``q1`` (n,) rad within the arm's velocity and effort limits, s.

    * Velocity: the peak speed 1.875·|Δ_j|/T stays within VELOCITY_SHARE of each joint's limit.
    * Effort: along the path τ(s) = G(q(s)) + D(s)·(T₀/T)² (D: the inertial, Coriolis and damping part
      of RNEA at the duration T₀; damping is taken as scaling with 1/T², the safe side). With
      ``payload_torque`` (n,) N·m, the largest a payload adds, on top. T is stretched until
      |G| + |payload| + |D|·(T₀/T)² ≤ EFFORT_SHARE·limit on every joint; where gravity alone exceeds
      that share, no duration helps, and the move keeps the velocity-limited one.
    """
    probe = QuinticTrajectory(q0, q1, mean_speed, robot=robot)
    if probe.duration == 0.0:
        return 0.0
    speed_limit = np.where(robot.velocity_limit > 0, robot.velocity_limit, np.inf)
    peak_speed = PEAK_SPEED_RATIO * np.abs(probe.delta)
    duration = max(probe.duration, float(np.max(peak_speed / (VELOCITY_SHARE * speed_limit))))
    probe = QuinticTrajectory(q0, q1, mean_speed, robot=robot, min_duration=duration)
    extra = np.zeros(robot.n) if payload_torque is None else np.abs(payload_torque)
    stretch = 1.0
    for t in np.linspace(0.0, duration, EFFORT_SAMPLES):
        q, v, a = probe.sample(t)
        gravity = robot.gravity_torque(q)
        dynamic = np.abs(robot.inverse_dynamics(q, v, a) - gravity)
        headroom = EFFORT_SHARE * robot.effort_limit - np.abs(gravity) - extra
        moving = (dynamic > 0) & (headroom > 0)
        if moving.any():
            stretch = max(stretch, float(np.max(np.sqrt(dynamic[moving] / headroom[moving]))))
    return duration * stretch
