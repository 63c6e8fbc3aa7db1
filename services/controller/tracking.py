"""Tracking control: the reference's own dynamics fed forward, PD on what is left.

    u = RNEA(q_d, q̇_d, q̈_d) + m̂·J_c(q_d)ᵀ(a_c − g) + M(q_d)·(Ω²·(q_d ⊖ q̂) + 2Ω·(q̇_d − q̂̇))

The feed-forward is the torque the nominal arm needs to follow the quintic exactly (Pinocchio's RNEA,
damping included) plus the payload's share, a point mass m̂ at the grasp point accelerating with it
(a_c: its classical acceleration along the reference). So PD corrects only what the model gets
wrong, and gains need not be soft to be safe, nor stiff to track: PD + gravity with the paper's soft
gains lets Katana's wrist stray 0.93 rad from its path, because it leaves the whole inertial torque
of the move to the position error. ``q_d ⊖ q̂`` is ``robot.difference``: a continuous joint's shortest
way round. The PD acts through the reference's inertia M(q_d), so every joint's error is a critically
damped loop at its ω_j at any pose; Ω comes from the model alone (``shared/profiles.py: tracking_bandwidth``).
"""

from __future__ import annotations

import numpy as np

from armscale.services.controller.pd_gravity import ClampedTorque
from armscale.shared.payload import GraspPoint
from armscale.shared.robot_model import RobotModel


class TrackingController:
    """Reference feed-forward (arm and payload) plus PD through M(q_d), clamped to the effort limits.

    Args:
        robot: the nominal (empty-arm) model.
        omega: each joint's closed-loop natural frequency (n,), rad/s.
        grasp: where the payload sits, for its share of the feed-forward.
    """

    def __init__(self, robot: RobotModel, omega: np.ndarray, grasp: GraspPoint) -> None:
        self.robot = robot
        self.grasp = grasp
        self.omega = np.asarray(omega, dtype=float)
        if self.omega.shape != (robot.n,) or np.any(self.omega <= 0) or not np.all(np.isfinite(self.omega)):
            raise ValueError(f"omega must be {robot.n} finite positive frequencies, got {self.omega}")
        self.clamp_count = 0

    def feed_forward(self, q_d: np.ndarray, v_d: np.ndarray, a_d: np.ndarray, payload_mass_kg: float) -> np.ndarray:
        """The torque (n,) N·m that moves the arm holding ``payload_mass_kg`` kg exactly along (q_d, q̇_d, q̈_d)."""
        tau = self.robot.inverse_dynamics(q_d, v_d, a_d)
        if payload_mass_kg > 0.0:
            frame, offset = self.grasp.frame, self.grasp.offset
            acceleration = self.robot.point_acceleration(q_d, v_d, a_d, frame, offset) - self.robot.gravity
            tau = tau + payload_mass_kg * self.robot.point_jacobian(q_d, frame, offset).T @ acceleration
        return tau

    def command(
        self, q_hat: np.ndarray, v_hat: np.ndarray, q_d: np.ndarray, v_d: np.ndarray, payload_mass_kg: float = 0.0,
        a_d: np.ndarray | None = None,
    ) -> ClampedTorque:
        """Torque for EKF state (q̂, q̂̇) and reference (q_d, q̇_d, q̈_d), rad, rad/s, rad/s², each (n,);
        ``a_d`` None: at rest, zero."""
        a_d = np.zeros(self.robot.n) if a_d is None else a_d
        omega = self.omega
        correction = omega**2 * self.robot.difference(q_hat, q_d) + 2.0 * omega * (v_d - v_hat)
        u = self.feed_forward(q_d, v_d, a_d, payload_mass_kg) + self.robot.mass_matrix(q_d) @ correction
        limit = self.robot.effort_limit
        clamped = np.abs(u) > limit
        if clamped.any():
            self.clamp_count += 1
        return ClampedTorque(np.clip(u, -limit, limit), clamped)
