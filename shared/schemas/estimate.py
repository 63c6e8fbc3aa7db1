"""``estimate/state`` and ``estimate/mass``: the estimator's per-sample outputs."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, field_validator

from armscale.shared.schemas.base import WireMessage, check_joint_count, joint_field

STATE_NAME_MAX = 256
"""Longest name of a tare or calibration file on the wire (``[estimator_service] tare_file`` is held to it)."""
COM_LIMIT_M = 10.0
"""Bound of a CoM coordinate and of its σ on the wire, m: beyond it a fit says nothing about the object."""
Coordinate = Annotated[float, Field(ge=-COM_LIMIT_M, le=COM_LIMIT_M)]
"""A position in the grasp frame, m."""
Deviation = Annotated[float, Field(ge=0, le=COM_LIMIT_M)]
"""A position's standard deviation, m."""


class StateEstimate(WireMessage):
    """The EKF's joint state for the controller, one per joint_state."""

    KEY = "estimate/state"
    stamp: float = Field(ge=0, description="stamp of the joint_state it was computed from, s.")
    seq: int = Field(ge=0, description="seq of the joint_state it was computed from.")
    q: list[float] = joint_field("EKF joint positions, rad.")
    dq: list[float] = joint_field("EKF joint velocities, rad/s (not `v`: that is every message's schema version).")
    payload_mass_kg: float = Field(
        ge=0, le=100, description="Mass the arm is confidently known to carry (0 if none yet), kg."
    )

    _lengths = field_validator("q", "dq")(check_joint_count)


class MassEstimate(WireMessage):
    """The estimator's mass for one sample, with why it is (or is not) valid."""

    KEY = "estimate/mass"
    stamp: float = Field(ge=0, description="stamp of the joint_state it was computed from, s.")
    seq: int = Field(ge=0, description="seq of the joint_state it was computed from.")
    mass_kg: float | None = Field(ge=-100, le=100, description="Mass estimate, kg; null while there is none.")
    std_kg: float | None = Field(ge=0, le=100, description="Its standard deviation, kg; null when unknown.")
    reason: str = Field(
        min_length=1, max_length=32,
        description="still | moving | weighed (valid); weighing | uncalibrated | settling | uncertain | "
        "ill_conditioned | speed_gate | theta_threshold | friction_band | friction_mismatch | friction_unmodelled.",
    )
    method: str = Field(min_length=1, max_length=16, description="Estimation method (lsq, smo, paper, momentum).")
    payload_changes: int = Field(default=0, ge=0, description="Grasps and releases detected since it started.")
    change_from_kg: float | None = Field(default=None, ge=-100, le=100, description="Mass before the latest one, kg.")
    change_to_kg: float | None = Field(default=None, ge=-100, le=100, description="Mass after the latest one, kg.")
    low_kg: float | None = Field(
        default=None, ge=0, le=100,
        description="Lightest mass the servos' gearbox friction leaves possible, kg; null without a friction model "
        "([estimator.friction]).",
    )
    high_kg: float | None = Field(
        default=None, ge=0, le=100,
        description="Heaviest mass it leaves possible, kg; null without a friction model, or while unbounded.",
    )
    com_offset_m: list[Coordinate] | None = Field(
        default=None, min_length=3, max_length=3,
        description="Fitted object CoM in the grasp frame, m (lsq with estimate_com); null when not fitted.",
    )
    com_std_m: list[Deviation] | None = Field(
        default=None, min_length=3, max_length=3, description="Standard deviation of each com_offset_m component, m."
    )
    tare: str = Field(
        default="none", min_length=1, max_length=STATE_NAME_MAX,
        description="The tare in force: the file it is stored in, `unsaved` (taken, no file named), or `none`.",
    )
    tare_covers_pose: bool | None = Field(
        default=None,
        description="Whether that tare applies at this sample's pose (near a pose it was taken at, or it holds "
        "everywhere); false: the mass is weighed without it here. Null without a tare.",
    )
    calibration: str = Field(
        default="none", min_length=1, max_length=STATE_NAME_MAX,
        description="The calibration in force: the file it was loaded from, or `none`.",
    )
