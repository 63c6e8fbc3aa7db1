"""``mass``: the reporter's answer to "what is in the gripper and how heavy is it?"."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from armscale.shared.schemas.base import WireMessage
from armscale.shared.schemas.estimate import STATE_NAME_MAX, Coordinate, Deviation

ReportState = Literal["settled", "estimating", "moving", "no_object", "uncertain", "invalid"]


class MassReport(WireMessage):
    """The latest report; published on change and answered on query."""

    KEY = "mass"
    robot: str = Field(min_length=1, max_length=64, description="Robot name (the <robot> key segment).")
    stamp: float = Field(ge=0, description="stamp of the newest estimate behind this report, s (gateway clock).")
    state: ReportState = Field(
        description="settled: stable within its σ, arm still. estimating: still, not stable yet. moving: the "
        "arm moves (mass_kg is the last settled value if any). no_object: settled near zero. uncertain: the "
        "servos' gearbox friction leaves the mass anywhere in [low_kg, high_kg], too wide to settle (estimate_reason "
        "friction_band), or no mass explains the torques (friction_mismatch). invalid: no usable estimate (no "
        "data, stale estimator, or a pose where the weight cannot be felt)."
    )
    mass_kg: float | None = Field(ge=-100, le=100, description="Mass, kg; null if there is none.")
    std_kg: float | None = Field(ge=0, le=100, description="Standard deviation of mass_kg, kg; null if unknown.")
    from_settled: bool = Field(description="True when mass_kg is the last settled value, kept through motion.")
    settled_stamp: float | None = Field(ge=0, description="stamp at which that value settled, s; null if never.")
    last_settled_kg: float | None = Field(
        default=None, ge=-100, le=100, description="The last settled mass, whatever the state, kg; null if never."
    )
    settled_age_s: float | None = Field(
        default=None, ge=0, le=1e9, description="Seconds (reporter's wall clock) since it last settled; null if never."
    )
    stale: bool = Field(
        default=False,
        description="True when last_settled_kg predates an estimator outage (silent, stalled or restarted) and "
        "has not been confirmed since: the object may have changed while nobody was looking.",
    )
    com_offset_m: list[Coordinate] | None = Field(
        default=None, min_length=3, max_length=3,
        description="The object's CoM in the grasp frame that goes with mass_kg (fitted with it), m; null if none.",
    )
    com_std_m: list[Deviation] | None = Field(
        default=None, min_length=3, max_length=3, description="Standard deviation of each com_offset_m component, m."
    )
    low_kg: float | None = Field(
        default=None, ge=0, le=100,
        description="Of the newest estimate: the lightest mass the servos' friction leaves possible, kg; null "
        "without a friction model.",
    )
    high_kg: float | None = Field(
        default=None, ge=0, le=100, description="The heaviest, kg; null without a friction model or while unbounded."
    )
    tare: str = Field(
        default="none", min_length=1, max_length=STATE_NAME_MAX,
        description="The tare in force behind mass_kg: its file, `unsaved` (taken, no file named), or `none`.",
    )
    tare_covers_pose: bool | None = Field(
        default=None,
        description="Whether that tare applied at the pose mass_kg was weighed at; false: the tare does not cover "
        "this pose, and the mass was weighed without it. Null without a tare.",
    )
    calibration: str = Field(
        default="none", min_length=1, max_length=STATE_NAME_MAX,
        description="The calibration in force behind mass_kg: its file, or `none`.",
    )
    estimate_reason: str = Field(max_length=32, description="reason of the newest estimate/mass behind it.")
    catalog_match: str | None = Field(
        default=None, max_length=64,
        description="The catalog object mass_kg most probably is, or 'unknown'; null without a mass.",
    )
    catalog_probability: float | None = Field(
        default=None, ge=0, le=1, description="Posterior probability of catalog_match ('unknown' included)."
    )
