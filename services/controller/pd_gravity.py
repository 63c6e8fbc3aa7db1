"""PD + gravity control on the EKF states: u = G(q̂) + Kp(q_d − q̂) + Kd(q̇_d − q̂̇)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.robot_model import RobotModel


@dataclass(frozen=True)
class TorqueCommand:
    """A controller output: ``tau`` (n,) N·m after clamping, and which joints were clamped (n,)."""

    tau: np.ndarray
    clamped: np.ndarray


class PDGravityController:
    """PD + gravity with per-joint gains, clamped to the joints' effort limits.

    Args:
        robot: the nominal (empty-arm) model whose G(q) is compensated.
        kp: proportional gains (n,), N·m/rad.
        kd: derivative gains (n,), N·m·s/rad.
    """

    def __init__(self, robot: RobotModel, kp: np.ndarray, kd: np.ndarray) -> None:
        self.robot = robot
        self.kp = np.asarray(kp, dtype=float)
        self.kd = np.asarray(kd, dtype=float)
        for name, gains in (("kp", self.kp), ("kd", self.kd)):
            if gains.shape != (robot.n,) or np.any(gains < 0) or not np.all(np.isfinite(gains)):
                raise ValueError(f"{name} must be {robot.n} finite non-negative gains, got {gains}")
        self.clamp_count = 0

    def command(self, q_hat: np.ndarray, v_hat: np.ndarray, q_d: np.ndarray, v_d: np.ndarray) -> TorqueCommand:
        u = self.robot.gravity_torque(q_hat) + self.kp * (q_d - q_hat) + self.kd * (v_d - v_hat)
        limit = self.robot.effort_limit
        clamped = np.abs(u) > limit
        if clamped.any():
            self.clamp_count += 1
        return TorqueCommand(np.clip(u, -limit, limit), clamped)
