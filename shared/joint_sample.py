"""One sample of the arm, as every gateway reports it and every estimator consumes it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from armscale.shared.schemas.joint_state import JointState


@dataclass(frozen=True)
class JointSample:
    """One sample of the arm.

    Attributes:
        stamp_s: sample time, s, on the gateway's clock (monotonic).
        seq: sample number, starting at 0.
        q: measured joint positions (n,), rad.
        tau_applied: torque (n,), N·m, applied during the interval that ends at this sample (the sim's
            clamped and quantized command; the Dynamixel gateway's torque from Present Current). Zero
            for the first sample.
        following: whether the gateway followed the commands when it took this sample (its ``safe_state`` is
            ``active``); False while it holds the arm itself (its watchdog, the start guard after the motors'
            Bus Watchdog stopped them, a limit), when what acted is not what the controller planned.
    """

    stamp_s: float
    seq: int
    q: np.ndarray
    tau_applied: np.ndarray
    following: bool = field(default=True, kw_only=True)

    @classmethod
    def from_message(cls, message: JointState) -> JointSample:
        """The sample a ``joint_state`` message carries."""
        return cls(message.stamp, message.seq, np.array(message.q, dtype=float), np.array(message.tau, dtype=float),
                   following=message.safe_state == "active")
