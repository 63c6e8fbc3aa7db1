"""``tare``: weigh the empty gripper, on request (a Zenoh query to the estimator)."""

from __future__ import annotations

from pydantic import Field

from armscale.shared.schemas.base import WireMessage


class TareRequest(WireMessage):
    """The query's payload (optional): how long to record the empty arm while it is still."""

    KEY = "tare"
    duration_s: float = Field(default=2.0, gt=0, le=60, description="Recording time of still samples, s.")
    clear: bool = Field(default=False, description="Drop the tare in force and its file instead of taking one.")


class TareResult(WireMessage):
    """The reply: what was fitted, and where it is stored (loaded again when the estimator restarts)."""

    KEY = "tare"
    robot: str = Field(min_length=1, max_length=64, description="Robot name.")
    ok: bool = Field(description="Whether the tare was taken and applied.")
    error: str = Field(default="", max_length=512, description="Why not, when ok is false.")
    samples: int = Field(default=0, ge=0, description="Still samples fitted.")
    rms_residual_nm: float = Field(default=0.0, ge=0, description="RMS empty-arm residual before the tare, N·m.")
    rms_after_nm: float = Field(default=0.0, ge=0, description="RMS left after it, N·m.")
    path: str = Field(
        default="", max_length=4096,
        description="File the tare is stored in (or was removed from, when cleared); empty when the deployment "
        "names none ([estimator_service] tare_file): the tare then lasts as long as the estimator process.",
    )
    cleared: bool = Field(default=False, description="The request cleared the tare: none is in force now.")
    poses: int = Field(default=0, ge=0, description="Rest poses the tare was recorded at.")
    holds_everywhere: bool = Field(
        default=False, description="Whether it applies at every pose; false: only near the poses it was recorded at."
    )
