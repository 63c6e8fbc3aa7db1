"""``goal`` and ``sim/payload``: requests from other subsystems, and the controller's answer to a goal."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from armscale.shared.schemas.base import WireMessage, check_joint_count, joint_field


class Goal(WireMessage):
    """Move the arm to ``q`` on a quintic trajectory (mean speed from the controller's config)."""

    KEY = "goal"
    q: list[float] = joint_field("Goal joint positions, rad.")

    _lengths = field_validator("q")(check_joint_count)


class GoalResult(WireMessage):
    """The controller's reply to a ``goal`` query: the goal accepted (the arm is on its way) or why not."""

    KEY = "goal"
    accepted: bool = Field(description="Whether the controller took the goal; it moves there from where the arm is.")
    reason: str = Field(default="", max_length=160, description="Why the goal was rejected; empty when accepted.")
    duration_s: float | None = Field(
        default=None, ge=0, le=1e6,
        description="Accepted: the move's expected length from the arm's last estimated pose, s; null before the "
        "controller has seen the arm, or on a rejection.",
    )


class CurrentGoal(WireMessage):
    """The goal the controller is taking the arm to: published on each change, and answered to a query."""

    KEY = "goal/current"
    q: list[float] | None = joint_field("The goal, rad; null while the controller holds the arm where it found it.")
    origin: Literal["accepted", "resumed", "none"] = Field(
        description="accepted: a goal sent to this controller; resumed: the last one a previous controller of this "
        "stack accepted, taken up after a restart; none: no goal yet."
    )

    _lengths = field_validator("q")(check_joint_count)


class SimPayload(WireMessage):
    """Sim gateway only: attach an object of ``mass_kg`` to the grasp frame (a grasp); 0 releases."""

    KEY = "sim/payload"
    mass_kg: float = Field(ge=0, le=100, description="Object mass, kg; 0 releases the object.")
    com_offset: list[float] | None = Field(
        default=None, min_length=3, max_length=3,
        description="Object CoM in the grasp frame, m; default: the robot profile's grasp point.",
    )


class SimPayloadResult(WireMessage):
    """The sim gateway's reply to a ``sim/payload`` query: the object attached (or released), or why not."""

    KEY = "sim/payload"
    accepted: bool = Field(description="Whether the simulated arm now holds mass_kg (0: released).")
    reason: str = Field(default="", max_length=160, description="Why the request was rejected; empty when accepted.")
    mass_kg: float | None = Field(
        default=None, ge=0, le=100, description="The mass now attached to the grasp frame, kg; null on a rejection."
    )
