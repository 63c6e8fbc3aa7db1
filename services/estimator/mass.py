"""From disturbance torques to a mass: the paper's wrist-pitch formula and least squares.

Sign convention, used everywhere: τ_o = M(q)·φ is the torque the object's weight (and, in motion,
its inertia) exerts on the joints. For a point mass m at the grasp point c,

    τ_o = m · J_c(q)ᵀ (g − c̈)

with J_c the point's translational Jacobian and g the gravity vector (world frame). At rest this is
m·y(q) with y = J_cᵀ g, the gravity regressor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.robot_model import RobotModel


@dataclass(frozen=True)
class GraspPoint:
    """Where the estimator assumes the object's centre of mass is: ``offset`` (m) in ``frame``."""

    frame: str
    offset: np.ndarray


@dataclass(frozen=True)
class WristPitchGeometry:
    """The paper's variables for one joint: τ_j = −m·g_eff·l·sin θ.

    Attributes:
        lever_m: l, distance from the joint axis to the object, m.
        theta_rad: θ, signed angle about the axis from "hanging" (lever along gravity), rad.
        g_eff: gravity component perpendicular to the axis, m/s² (= |g| for the paper's joint).
    """

    lever_m: float
    theta_rad: float
    g_eff: float


def wrist_pitch_geometry(robot: RobotModel, q: np.ndarray, joint: int, grasp: GraspPoint) -> WristPitchGeometry:
    """θ and l for ``joint`` at ``q``, computed from the model rather than typed in."""
    axis_info = robot.joint_axes(q)[joint]
    axis = axis_info.axis / np.linalg.norm(axis_info.axis)
    lever = robot.point_position(q, grasp.frame, grasp.offset) - axis_info.origin
    lever_perp = lever - axis * (axis @ lever)
    g_perp = robot.gravity - axis * (axis @ robot.gravity)
    g_eff = float(np.linalg.norm(g_perp))
    length = float(np.linalg.norm(lever_perp))
    if g_eff == 0.0 or length == 0.0:
        return WristPitchGeometry(length, 0.0, g_eff)
    g_hat = g_perp / g_eff
    theta = math.atan2(float(axis @ np.cross(g_hat, lever_perp)), float(g_hat @ lever_perp))
    return WristPitchGeometry(length, theta, g_eff)


def select_paper_joint(
    robot: RobotModel, q: np.ndarray, grasp: GraspPoint, max_axis_gravity_cos: float = 0.2, min_lever_m: float = 0.02
) -> int:
    """The paper's reusability rule: the joint nearest the tip whose axis is perpendicular to gravity.

    "Perpendicular" allows |cos(axis, g)| ≤ ``max_axis_gravity_cos``. A joint whose axis runs
    through the object (a wrist roll along the gripper) feels no torque from it whatever its axis
    does, so it must also hold the object at least ``min_lever_m`` away; the paper's rule leaves
    that implicit.
    """
    g_hat = robot.gravity / np.linalg.norm(robot.gravity)
    axes = robot.joint_axes(q)
    for joint in reversed(range(robot.n)):
        norm = np.linalg.norm(axes[joint].axis)
        if norm == 0.0:
            continue
        if abs(axes[joint].axis @ g_hat) / norm > max_axis_gravity_cos:
            continue
        if wrist_pitch_geometry(robot, q, joint, grasp).lever_m >= min_lever_m:
            return joint
    raise ValueError("no joint has an axis perpendicular to gravity and a lever to the object at this pose")


def paper_mass(tau_joint: float, geometry: WristPitchGeometry) -> float:
    """Equation (mass): m = −τ_j / (g·l·sin θ)."""
    return -tau_joint / (geometry.g_eff * geometry.lever_m * math.sin(geometry.theta_rad))


@dataclass(frozen=True)
class LeastSquaresMass:
    """m̂ and its standard deviation from one least-squares solve τ_o ≈ m·y."""

    mass_kg: float
    std_kg: float


def least_squares_mass(tau_o: np.ndarray, regressor: np.ndarray) -> LeastSquaresMass:
    """Solve τ_o ≈ m·y over all joints at one instant (n,) → m, with the residual's spread."""
    yy = float(regressor @ regressor)
    mass = float(regressor @ tau_o) / yy
    residual = tau_o - mass * regressor
    dof = max(len(tau_o) - 1, 1)
    return LeastSquaresMass(mass, math.sqrt(float(residual @ residual) / dof / yy))


class RecursiveMassLeastSquares:
    """Exponentially weighted recursive least squares for a scalar mass over samples τ_o,k ≈ m·y_k.

    Forgetting with time constant ``memory_s`` lets early samples (taken while the arm was still
    settling) fade instead of biasing the answer for ever.

    The estimate is the weighted mean of the per-sample solutions m_k = y_kᵀτ_k / y_kᵀy_k with
    weights a_k = w_k·‖y_k‖² (w_k the forgetting weight), and its standard deviation is that of a
    weighted mean of a correlated series: the weighted spread of m_k, times Σa²/(Σa)², times
    (1+ρ)/(1−ρ) for the lag-one autocorrelation ρ of m_k − m̂. The residuals are low-pass filtered
    upstream, so consecutive samples are far from independent (ρ ≈ 0.9-0.99, capped at 0.99); treating them as
    independent would claim a σ ten times too small.
    """

    def __init__(self, sample_period_s: float, memory_s: float) -> None:
        self.forget = math.exp(-sample_period_s / memory_s)
        self.reset()

    def reset(self) -> None:
        self.count = 0
        self._syy = 0.0
        self._sy_tau = 0.0
        self._sa2 = 0.0
        self._sam2 = 0.0
        self._samples = 0.0
        self._rho_num = 0.0
        self._rho_den = 0.0
        self._last_deviation: float | None = None

    @property
    def mass_kg(self) -> float:
        return self._sy_tau / self._syy if self._syy > 0 else math.nan

    @property
    def mean_regressor_norm(self) -> float:
        """RMS of ‖y‖ over the weighted samples: how well the data pins the mass down, N·m/kg."""
        return math.sqrt(self._syy / self._samples) if self._samples > 0 else 0.0

    def update(self, tau_o: np.ndarray, regressor: np.ndarray) -> None:
        lam = self.forget
        weight = float(regressor @ regressor)
        self._samples = lam * self._samples + 1.0
        self.count += 1
        if weight <= 0.0:
            self._syy *= lam
            self._sy_tau *= lam
            return
        sample_mass = float(regressor @ tau_o) / weight
        self._syy = lam * self._syy + weight
        self._sy_tau = lam * self._sy_tau + weight * sample_mass
        self._sa2 = lam * lam * self._sa2 + weight * weight
        self._sam2 = lam * self._sam2 + weight * sample_mass * sample_mass
        deviation = sample_mass - self.mass_kg
        if self._last_deviation is not None:
            self._rho_num = lam * self._rho_num + deviation * self._last_deviation
            self._rho_den = lam * self._rho_den + deviation * deviation
        self._last_deviation = deviation

    @property
    def std_kg(self) -> float:
        if self.count < 3 or self._syy <= 0:
            return math.inf
        spread = max(self._sam2 / self._syy - self.mass_kg**2, 0.0)
        rho = self._rho_num / self._rho_den if self._rho_den > 0 else 0.0
        rho = min(max(rho, 0.0), 0.99)
        return math.sqrt(spread * self._sa2 / self._syy**2 * (1 + rho) / (1 - rho))
