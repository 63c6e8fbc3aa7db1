"""``gesture``, ``gesture/plan``, ``calibrate``: the weighing gesture on request, its plan, the servo calibration.

The controller makes the gesture (on a ``gesture`` query, or by itself once the arm rests at a goal with
``[gesture] enabled``) and puts its plan on ``gesture/plan``; the estimator builds the same
:class:`~armscale.shared.gesture.WeighingGesture` from it and weighs on its plateaus. A ``calibrate`` query
asks the estimator to keep one gesture as a calibration pass (gripper empty, or holding a reference mass),
to fit the servos' calibration from the two, or to drop it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from armscale.shared.gesture import GestureConfig
from armscale.shared.schemas.base import WireMessage, check_joint_count, joint_field

REASON_CHARS = 240
"""Bound of a refusal's reason on the wire."""


class GestureRequest(WireMessage):
    """The ``gesture`` query's payload (optional): make the weighing gesture from the pose the arm rests at."""

    KEY = "gesture"
    delay_s: float = Field(
        default=0.0, ge=0, le=60,
        description="Start this long after the controller takes the request, s (on the samples' clock): time for "
        "the arm to settle after a payload change.",
    )


class GestureResult(WireMessage):
    """The controller's reply to a ``gesture`` query: the gesture planned, or why not."""

    KEY = "gesture"
    accepted: bool = Field(description="Whether the controller planned the gesture.")
    reason: str = Field(default="", max_length=REASON_CHARS, description="Why not, when rejected; empty otherwise.")
    busy: bool = Field(
        default=False, description="Rejected for now only (the arm moving to a goal, a gesture running): ask again."
    )
    t0: float | None = Field(
        default=None, ge=0, description="Its start on the samples' clock (joint_state stamps), s; it names the gesture."
    )
    duration_s: float | None = Field(default=None, ge=0, le=3600, description="How long it lasts, s.")
    joints: list[int] = Field(default_factory=list, max_length=64, description="The joints it sweeps, 0-based.")


class GesturePlan(WireMessage):
    """A gesture the controller makes: the estimator rebuilds it (WeighingGesture(config, q0, joints, t0))."""

    KEY = "gesture/plan"
    t0: float = Field(ge=0, description="Start on the samples' clock (joint_state stamps), s.")
    q0: list[float] = joint_field("The rest pose it sweeps from and returns to, rad.")
    joints: list[int] = Field(min_length=1, max_length=64, description="The joints swept, 0-based, in order.")
    config: GestureConfig = Field(description="The [gesture] section it was planned with (speeds, ramps, windows).")
    aborted: bool = Field(
        default=False, description="The gesture of this t0 was cut short (a new goal, a resumed state stream): "
        "weigh nothing on it.",
    )

    _lengths = field_validator("q0")(check_joint_count)


CalibrationPhase = Literal["empty", "reference", "fit", "clear"]


class CalibrationRequest(WireMessage):
    """The ``calibrate`` query's payload: one step of a calibration."""

    KEY = "calibrate"
    phase: CalibrationPhase = Field(
        description="empty / reference: keep the gesture starting at gesture_t0 as the pass with the gripper empty "
        "/ holding reference_kg (answered when it ends); fit: fit both passes, store and apply the result; clear: "
        "drop the calibration in force, and its file.",
    )
    gesture_t0: float | None = Field(
        default=None, ge=0, description="empty, reference: the gesture's t0 (the controller's GestureResult), s."
    )
    reference_kg: float | None = Field(
        default=None, gt=0, le=100, description="reference: the mass held, kg."
    )
    append: bool = Field(
        default=False, description="empty, reference: add this gesture to the pass's earlier ones (more windows, "
        "a tighter fit); false: the pass starts afresh with it.",
    )
    timeout_s: float = Field(
        default=60.0, gt=0, le=600, description="empty, reference: longest wait for the gesture to end, s."
    )

    @model_validator(mode="after")
    def _phase_fields(self) -> CalibrationRequest:
        if self.phase in ("empty", "reference") and self.gesture_t0 is None:
            raise ValueError(f"phase {self.phase} needs gesture_t0")
        if self.phase == "reference" and self.reference_kg is None:
            raise ValueError("phase reference needs reference_kg")
        return self


class CalibrationResult(WireMessage):
    """The estimator's reply: a pass kept, a calibration fitted (and where it is stored), or why not."""

    KEY = "calibrate"
    robot: str = Field(min_length=1, max_length=64, description="Robot name.")
    phase: CalibrationPhase | None = Field(description="The request's phase; null when it could not be decoded.")
    ok: bool = Field(description="Whether the step was done.")
    error: str = Field(default="", max_length=512, description="Why not, when ok is false.")
    cut_short: bool = Field(
        default=False, description="Not ok because the pass's gesture was aborted before its end (a new goal, the "
        "state stream resuming after a gap): nothing is wrong with the request, and another gesture may succeed.",
    )
    windows: int = Field(default=0, ge=0, description="Plateau windows: of the pass so far, or fitted over both.")
    weighed_kg: float | None = Field(
        default=None, ge=0, le=100, description="A pass: what its gesture weighed, with the calibration in force, kg."
    )
    joints: list[int] = Field(default_factory=list, max_length=64, description="fit: the joints calibrated, 0-based.")
    torque_gain: list[float] = Field(
        default_factory=list, max_length=64,
        description="fit: k_j, true over datasheet torque constant, per joint (1: not swept).",
    )
    torque_gain_std: list[float] = Field(default_factory=list, max_length=64, description="fit: σ of each k_j.")
    friction_scale: list[float] = Field(default_factory=list, max_length=64,
                                        description="fit: λ_j, the friction budget's scale, per joint (1: not swept).")
    friction_scale_std: list[float] = Field(default_factory=list, max_length=64, description="fit: σ of each λ_j.")
    rms_residual_nm: float | None = Field(default=None, ge=0, description="fit: RMS plateau residual after it, N·m.")
    path: str = Field(
        default="", max_length=4096,
        description="fit, clear: the file it is stored in (or was removed from); empty when the deployment names none "
        "([estimator_service] calibration_file): it then lasts as long as the estimator process.",
    )
