"""The masses a servo's gearbox friction leaves possible: an interval every estimate must stay inside.

A geared servo at rest holds its load with any current inside its friction budget B
(:mod:`armscale.shared.friction`; about ±(0.12 + 0.5·|τ|) N·m for an MX-106 under BAM's model m6).
So at rest the measured torque says only, per joint j,

    |u_j − G_j(q) − m·Y_j(c)| ≤ W_j,    W_j = (1 + ε)·B_j(u_j) + δ·|u_j| + noise_j

with u the torque the gateway reports (current × the datasheet's torque constant), G the empty
arm's gravity torque, Y(c) = −J_cᵀg the torque one kilogram at CoM c needs, δ the torque
constant's uncertainty and ε the friction budget's. A CoM within ``com_radius_m`` of the assumed
grasp point c₀ moves Y_j by at most ρ_j = ‖∂Y_j/∂c‖·radius. For m ≥ 0 this is two linear
bounds on m per joint,

    m·(Y_j + ρ_j) ≥ r_j − W_j,    m·(Y_j − ρ_j) ≤ r_j + W_j,    r_j = u_j − G_j(q),

and the mass lies in the intersection over joints and over every still block (0.25 s of means)
since the last grasp or release: a 1-D linear program, solved exactly by taking the tightest
bound on each side.

Why this and not a point estimate: once the controller compensates m̂ (any m̂), friction absorbs
the difference and u − G(q) hands m̂ back; the estimate confirms itself (issue #11: +236% at σ 9 g,
`settled`). The interval does not depend on what the controller assumed, so it cannot be talked
into a wrong value: it contains the true mass whatever the belief, and the estimator publishes a
mass only where the interval is as narrow as its σ allows.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from armscale.shared.friction import FrictionBudget
from armscale.shared.payload import GraspPoint
from armscale.shared.robot_model import RobotModel
from armscale.shared.servos import load_servo

BLOCK_S = 0.25
"""Still samples are averaged in blocks of this, s: the encoder noise averages out, and a block is short
enough that a grasp falls into few of them."""
MAX_BLOCKS = 240
"""Blocks kept (a minute of rest): older rest poses add little, and the intersection stays cheap."""


@dataclass(frozen=True)
class MassBounds:
    """[low, high] kg: the masses the friction leaves possible (low ≥ 0); ``empty`` when none fits."""

    low_kg: float
    high_kg: float

    @property
    def empty(self) -> bool:
        return self.low_kg > self.high_kg

    @property
    def half_width_kg(self) -> float:
        return 0.5 * (self.high_kg - self.low_kg)


class FrictionBand:
    """Intersects the per-joint friction bounds of every still block since :meth:`reset`.

    Args:
        robot: the nominal (empty-arm) model.
        grasp: the assumed grasp point c₀.
        servos: each joint's servo name (n,), as in ``shared/actuators/``.
        model: the BAM model ('m1' … 'm6') whose budget bounds the friction.
        torque_constant_uncertainty: δ, relative.
        friction_uncertainty: ε, relative.
        com_radius_m: how far the CoM may be from c₀, m.
        sample_period_s: h, s.
    """

    def __init__(self, robot: RobotModel, grasp: GraspPoint, servos: list[str], model: str,
                 torque_constant_uncertainty: float, friction_uncertainty: float, com_radius_m: float,
                 sample_period_s: float) -> None:
        if len(servos) != robot.n:
            raise ValueError(f"friction bounds need {robot.n} servos, one per joint, got {servos}")
        self.robot = robot
        self.grasp = grasp
        self.budget = FrictionBudget(model, [load_servo(name).friction(model) for name in servos])
        self.delta = torque_constant_uncertainty
        self.epsilon = friction_uncertainty
        self.com_radius_m = com_radius_m
        self.block_samples = max(1, round(BLOCK_S / sample_period_s))
        self._blocks: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=MAX_BLOCKS)
        self.reset()

    def reset(self) -> None:
        """Forget every block: the gripper's content changed."""
        self._blocks.clear()
        self._sum_u = np.zeros(self.robot.n)
        self._sum_u2 = np.zeros(self.robot.n)
        self._sum_q = np.zeros(self.robot.n)
        self._count = 0
        self.bounds: MassBounds | None = None
        """The intersection so far; None before the first still block."""

    def add(self, q: np.ndarray, u: np.ndarray, still: bool) -> None:
        """One sample: q (n,) rad, u (n,) N·m the torque applied; only runs of still samples make blocks."""
        if not still:
            self._sum_u[:] = 0.0
            self._sum_u2[:] = 0.0
            self._sum_q[:] = 0.0
            self._count = 0
            return
        self._sum_u += u
        self._sum_u2 += u * u
        self._sum_q += q
        self._count += 1
        if self._count < self.block_samples:
            return
        k = self._count
        q_mean, u_mean = self._sum_q / k, self._sum_u / k
        u_spread = np.sqrt(np.maximum(self._sum_u2 / k - u_mean**2, 0.0))
        self._sum_u[:] = 0.0
        self._sum_u2[:] = 0.0
        self._sum_q[:] = 0.0
        self._count = 0
        self._blocks.append(self._block_bounds(q_mean, u_mean, u_spread))
        lows = np.array([low for low, _ in self._blocks])
        highs = np.array([high for _, high in self._blocks])
        self.bounds = MassBounds(max(float(lows.max()), 0.0), float(highs.min()))

    def _largest_budget(self, u: np.ndarray) -> np.ndarray:
        """An upper bound (n,) N·m on the budget of a servo at rest showing ``u`` (n,) N·m, whatever it holds.

        The budget grows with the motor torque τ_m = k·u (k within 1 ± δ) and with the load τ_e the links put
        on the joint, which at rest is −(τ_m + f), so at most |τ_m| + budget in size. Starting from τ_e = −τ_m
        and taking the load at that bound twice more converges: a load's own share of the budget is a few
        percent (BAM's MX-106 m6: 0.02 + 0.09 at rest), so the third pass adds well under 1% of the second.
        """
        tau_m = u * (1.0 + self.delta)
        still = np.zeros_like(u)
        budget = self.budget(tau_m, -tau_m, still)
        for _ in range(2):
            load = np.sign(u) * (np.abs(tau_m) + (1.0 + self.epsilon) * budget)
            budget = np.maximum(budget, self.budget(tau_m, -load, still))
        return budget

    def _block_bounds(self, q: np.ndarray, u: np.ndarray, u_spread: np.ndarray) -> tuple[float, float]:
        """(low, high) kg that one block's joints allow together."""
        robot = self.robot
        r = u - robot.gravity_torque(q)
        payload = -robot.payload_gravity_regressor(q, self.grasp.frame, self.grasp.offset)
        # The CoM's lever: ∂Y/∂c is the gravity wrench regressor's moment columns (N·m per kg·m).
        lever = robot.gravity_wrench_regressor(q, self.grasp.frame)[:, 1:]
        rho = np.linalg.norm(lever, axis=1) * self.com_radius_m
        budget = self._largest_budget(u)
        # The spread of a block's samples, not its mean's σ: the samples are strongly autocorrelated.
        width = (1.0 + self.epsilon) * budget + self.delta * np.abs(u) + 3.0 * u_spread
        low, high = 0.0, math.inf
        for slope, bound, is_lower in ((payload + rho, r - width, True), (payload - rho, r + width, False)):
            # slope·m ≥ bound (is_lower) or slope·m ≤ bound; a non-positive slope turns the inequality round.
            for a, b in zip(slope, bound, strict=True):
                if abs(a) < 1e-9:
                    if (is_lower and b > 0) or (not is_lower and b < 0):
                        return math.inf, -math.inf  # no mass explains this joint
                    continue
                limit = b / a
                if (a > 0) == is_lower:
                    low = max(low, limit)
                else:
                    high = min(high, limit)
        return low, high
