"""The estimator as a library: one :meth:`MassEstimator.update` per gateway sample.

Methods (``EstimatorConfig.method``):

* ``paper`` - the paper, faithfully: super-twisting SMO, 4th-order Butterworth on the injection z2,
  τ_o = M(q)·φ, m = −τ_j/(g·l·sin θ) on the joint the paper's rule picks, zero (no estimate)
  while ‖q̂̇‖ exceeds the speed gate or |θ| is under its threshold.
* ``smo`` - the same SMO, but all joints at once by least squares, τ_o ≈ m·J_cᵀ(g − c̈). Both sides
  go through the *same* Butterworth (LP[M·z2] ≈ m·LP[y]); filtering only τ_o, as the paper does,
  pairs a signal delayed by the filter's ~0.4 s group delay with an undelayed regressor.
* ``hybrid`` (default) - the ``smo`` estimate while the arm moves; once it is still, recursive
  least squares on the residual of the empty arm's dynamics taken straight from the samples,
  in momentum form so that no acceleration is differentiated out of the encoder:

      τ_o = G(q) + B·q̇ − u + d/dt(M(q)·q̇)      (the Coriolis terms, O(q̇²), are dropped)

  Both τ_o and the regressor y = J_cᵀg go through one 2nd-order Butterworth, and the derivative
  is taken of the filtered momentum. q̇ is the SMO's velocity, unbiased through the disturbance.
  At rest the SMO's sign() turns every count of encoder noise into ±α of injection, while this
  residual carries that noise only through G(q)'s gentle slope and a filtered momentum: it is an
  order of magnitude smoother for the same data (see bench/accuracy.py). The momentum term
  matters: the arm creeps towards its final pose for a second or more, and M·q̈ of that creep
  is several percent of the payload's torque.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from gateway.sim.plant import JointSample
from services.estimator.ekf import EKFConfig, ExtendedKalmanFilter
from services.estimator.lowpass import ButterworthLowpass, WindowedSlope
from services.estimator.mass import (
    GraspPoint,
    RecursiveMassLeastSquares,
    WristPitchGeometry,
    least_squares_mass,
    paper_mass,
    select_paper_joint,
    wrist_pitch_geometry,
)
from services.estimator.smo import SMOConfig, SuperTwistingObserver
from shared.robot_model import RobotModel

Method = Literal["hybrid", "smo", "paper"]
METHODS: tuple[str, ...] = ("hybrid", "smo", "paper")


class EstimatorConfig(BaseModel):
    """Everything the estimator service needs besides the robot."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    method: Method = Field(default="hybrid", description="Mass estimation method.")
    smo: SMOConfig = Field(default_factory=SMOConfig, description="Super-twisting observer.")
    ekf: EKFConfig = Field(default_factory=EKFConfig, description="Extended Kalman filter.")
    filter_cutoff_hz: float = Field(
        default=1.0, gt=0, le=100, description="Butterworth cutoff on the SMO injection, Hz."
    )
    filter_order: int = Field(default=4, ge=1, le=10, description="Butterworth order.")
    speed_gate: float = Field(
        default=0.5, gt=0, le=100, description="paper: no estimate while ‖q̂̇‖₂ exceeds this, rad/s."
    )
    velocity_window_s: float = Field(
        default=0.252, gt=0, le=10,
        description="q̂̇ for gating and stillness: slope of the measured positions over this window, s.",
    )
    theta_threshold: float = Field(
        default=0.2, ge=0, le=1.5, description="paper: no estimate while θ is within this of hanging/upright, rad."
    )
    still_speed: float = Field(
        default=0.02, gt=0, le=10, description="hybrid: the arm is still while every |q̂̇| is below this, rad/s."
    )
    static_memory_s: float = Field(
        default=2.0, gt=0, le=3600, description="hybrid: forgetting time constant of the still-arm RLS, s."
    )
    static_cutoff_hz: float = Field(
        default=2.0, gt=0, le=100, description="hybrid: cutoff of the still-arm residual's Butterworth, Hz."
    )
    static_min_samples: int = Field(
        default=25, ge=1, le=100_000, description="hybrid: still samples before the RLS replaces the SMO."
    )
    min_lever_m: float = Field(
        default=0.03, gt=0, le=10,
        description="No estimate while the object's weight has less leverage than 1 kg at this distance, m.",
    )


@dataclass(frozen=True)
class EstimatorTick:
    """The estimator's output for one sample.

    Attributes:
        stamp_s: the sample's stamp, s.
        q_ekf, v_ekf: EKF positions (n,) rad and velocities (n,) rad/s, for the controller.
        q_smo, v_smo: SMO positions and velocities, same units.
        tau_o: the method's disturbance torque estimate (n,), N·m.
        mass_kg: mass estimate, kg, or None while the method cannot estimate.
        std_kg: its standard deviation, kg (inf when unknown).
        reason: why the estimate is what it is: ``still``, ``moving``, ``settling``, ``speed_gate``,
            ``ill_conditioned`` or ``theta_threshold``.
    """

    stamp_s: float
    q_ekf: np.ndarray
    v_ekf: np.ndarray
    q_smo: np.ndarray
    v_smo: np.ndarray
    tau_o: np.ndarray
    mass_kg: float | None
    std_kg: float
    reason: str


class MassEstimator:
    """SMO + EKF + mass, driven by joint samples.

    Args:
        robot: the nominal model (the empty arm; it never includes the payload).
        smo_lambda, smo_alpha: super-twisting gains (config values override them).
        grasp: where the object is assumed to sit.
        config: estimator settings.
        sample_period_s: the gateway's sample period, s.
        reference_pose: pose at which the paper's joint is chosen (the grasp pose), rad.
    """

    def __init__(
        self,
        robot: RobotModel,
        smo_lambda: float,
        smo_alpha: float,
        grasp: GraspPoint,
        config: EstimatorConfig,
        sample_period_s: float,
        reference_pose: np.ndarray,
    ) -> None:
        self.robot = robot
        self.grasp = grasp
        self.config = config
        self.h = sample_period_s
        n = robot.n
        self.smo = SuperTwistingObserver(
            robot, config.smo.smo_lambda or smo_lambda, config.smo.smo_alpha or smo_alpha, config.smo
        )
        self.ekf = ExtendedKalmanFilter(robot, config.ekf, sample_period_s)
        rate = 1.0 / sample_period_s
        self.injection_filter = ButterworthLowpass(config.filter_cutoff_hz, rate, n, config.filter_order)
        self.regressor_filter = ButterworthLowpass(config.filter_cutoff_hz, rate, n, config.filter_order)
        # q̂̇ for gating and stillness. Not the EKF's: its model lacks the payload,
        # so its velocity carries a steady bias of about 2ζφ/ω while the arm holds one (the paper
        # notes the EKF's "big error"), tenths of a rad/s here. Nor the SMO's, whose noise at rest
        # (see WindowedSlope) is the size of the stillness threshold itself.
        self.velocity_filter = WindowedSlope(max(2, round(config.velocity_window_s * rate)), sample_period_s, n)
        self.velocity = np.zeros(n)
        self.static_rls = RecursiveMassLeastSquares(sample_period_s, config.static_memory_s)
        self.static_filter = ButterworthLowpass(config.static_cutoff_hz, rate, 3 * n, order=2)
        self._momentum_prev = np.zeros(n)
        self._delay: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.velocity_filter.weights.size // 2 + 1)
        self.paper_joint = select_paper_joint(robot, reference_pose, grasp) if config.method == "paper" else None
        self.min_regressor = float(np.linalg.norm(robot.gravity)) * config.min_lever_m
        self._tau_prev = np.zeros(n)

    def reset(self, sample: JointSample) -> EstimatorTick:
        """Start from a first sample, with the arm assumed at rest."""
        self.smo.reset(sample.q)
        self.ekf.reset(sample.q)
        self.injection_filter.reset()
        self.regressor_filter.reset()
        self.velocity_filter.reset()
        self.velocity = np.zeros(self.robot.n)
        self.static_rls.reset()
        n = self.robot.n
        regressor = self.robot.payload_gravity_regressor(sample.q, self.grasp.frame, self.grasp.offset)
        self.static_filter.reset(np.concatenate([np.zeros(2 * n), regressor]))
        self._momentum_prev = np.zeros(n)
        return EstimatorTick(
            sample.stamp_s, self.ekf.q.copy(), self.ekf.v.copy(), sample.q.copy(), np.zeros(n), np.zeros(n),
            None, math.inf, "settling",
        )

    def update(self, sample: JointSample) -> EstimatorTick:
        tau = sample.tau_applied
        self.ekf.predict(tau)
        self.ekf.update(sample.q)
        self.smo.update(sample.q, tau, self.h)
        self.velocity = self.velocity_filter(sample.q)
        q = sample.q
        method = self.config.method
        if method == "paper":
            tau_o, mass, std, reason = self._paper(q)
        else:
            tau_o, mass, std, reason = self._least_squares(q)
            if method == "hybrid":
                tau_o, mass, std, reason = self._hybrid(q, tau, tau_o, mass, std, reason)
        return EstimatorTick(
            sample.stamp_s, self.ekf.q.copy(), self.ekf.v.copy(), self.smo.q_hat.copy(), self.smo.v_hat.copy(),
            tau_o, mass, std, reason,
        )

    def _paper(self, q: np.ndarray) -> tuple[np.ndarray, float | None, float, str]:
        phi = self.injection_filter(self.smo.z2)
        tau_o = self.robot.mass_matrix(q) @ phi
        if float(np.linalg.norm(self.velocity)) > self.config.speed_gate:
            return tau_o, None, math.inf, "speed_gate"
        assert self.paper_joint is not None
        geometry: WristPitchGeometry = wrist_pitch_geometry(self.robot, q, self.paper_joint, self.grasp)
        theta = abs(geometry.theta_rad)
        if min(theta, math.pi - theta) < self.config.theta_threshold or geometry.lever_m < self.config.min_lever_m:
            return tau_o, None, math.inf, "theta_threshold"
        return tau_o, paper_mass(float(tau_o[self.paper_joint]), geometry), math.inf, "still"

    def _least_squares(self, q: np.ndarray) -> tuple[np.ndarray, float | None, float, str]:
        smo = self.smo
        acceleration = smo.f + smo.z2
        point_acc = self.robot.point_acceleration(q, smo.v_hat, acceleration, self.grasp.frame, self.grasp.offset)
        jacobian = self.robot.point_jacobian(q, self.grasp.frame, self.grasp.offset)
        regressor = self.regressor_filter(jacobian.T @ (self.robot.gravity - point_acc))
        tau_o = self.injection_filter(self.robot.mass_matrix(q) @ smo.z2)
        if float(np.linalg.norm(regressor)) < self.min_regressor:
            return tau_o, None, math.inf, "ill_conditioned"
        fit = least_squares_mass(tau_o, regressor)
        reason = "still" if self._is_still() else "moving"
        return tau_o, fit.mass_kg, fit.std_kg, reason

    def _hybrid(
        self, q: np.ndarray, tau: np.ndarray, tau_o: np.ndarray, mass: float | None, std: float, reason: str
    ) -> tuple[np.ndarray, float | None, float, str]:
        n = self.robot.n
        # The window's slope is the velocity at its centre: pair it with that sample's q and τ.
        self._delay.append((q, tau))
        q, tau = self._delay[0]
        v = self.velocity
        filtered = self.static_filter(
            np.concatenate([
                self.robot.gravity_torque(q) + self.robot.damping * v - tau,
                self.robot.mass_matrix(q) @ v,
                self.robot.payload_gravity_regressor(q, self.grasp.frame, self.grasp.offset),
            ])
        )
        momentum = filtered[n : 2 * n]
        static_tau_o = filtered[:n] + (momentum - self._momentum_prev) / self.h
        self._momentum_prev = momentum
        regressor = filtered[2 * n :]
        if not self._is_still():
            self.static_rls.reset()
            return tau_o, mass, std, reason
        self.static_rls.update(static_tau_o, regressor)
        if float(np.linalg.norm(regressor)) < self.min_regressor:
            return static_tau_o, None, math.inf, "ill_conditioned"
        if self.static_rls.count < self.config.static_min_samples:
            return tau_o, mass, std, "settling" if mass is not None else reason
        return static_tau_o, self.static_rls.mass_kg, self.static_rls.std_kg, "still"

    def _is_still(self) -> bool:
        return float(np.max(np.abs(self.velocity))) < self.config.still_speed
