"""``joint_state``: what the gateway measured, and the torque it actually applied."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from armscale.shared.schemas.base import WireMessage, check_joint_count, joint_field

GatewayState = Literal["active", "hold", "damp", "torque_off"]
SAFE_REASON_MAX_CHARS = 120


class JointState(WireMessage):
    """One gateway sample, published at the sample rate (250 Hz by default)."""

    KEY = "joint_state"
    stamp: float = Field(ge=0, description="Monotonic sample time on the gateway's clock, s.")
    seq: int = Field(ge=0, description="Sample number since the gateway started, +1 per sample.")
    wall_stamp: float | None = Field(
        default=None, ge=0, description="The same instant on the gateway computer's wall clock, s since the UNIX "
        "epoch, for outside consumers whose messages carry epoch time (ROS headers); null from older gateways.",
    )
    q: list[float] = joint_field("Measured joint positions, rad.")
    tau: list[float] = joint_field(
        "Torque actually applied during the interval that ends at this sample (after clamping and "
        "quantization; Present Current on Dynamixel), N·m."
    )
    safe_state: GatewayState = Field(
        default="active", description="Whether the gateway follows commands (active) or holds the arm itself."
    )
    safe_reason: str = Field(
        default="", max_length=SAFE_REASON_MAX_CHARS,
        description="Why the gateway is in its safe state (empty while active).",
    )

    _lengths = field_validator("q", "tau")(check_joint_count)
