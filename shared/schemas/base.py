"""What every wire message shares: strict pydantic models and joint-count checks."""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo

SCHEMA_VERSION = 1


class WireMessage(BaseModel):
    """A message on a documented key: a msgpack map whose ``v`` is the schema version.

    Decoding is strict: unknown keys, non-finite floats and wrong types are rejected, and
    joint-indexed arrays must have the length given as ``n_joints`` in the validation context.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True, frozen=True)

    KEY: ClassVar[str]
    v: int = Field(default=SCHEMA_VERSION, ge=SCHEMA_VERSION, le=SCHEMA_VERSION, description="Schema version.")


def check_joint_count(values: list[float] | None, info: ValidationInfo) -> list[float] | None:
    """Reject a joint-indexed array whose length is not the robot's joint count."""
    expected = (info.context or {}).get("n_joints")
    if values is not None and expected is not None and len(values) != expected:
        raise ValueError(f"has {len(values)} values, the robot has {expected} joints")
    return values


def joint_field(description: str) -> Any:
    return Field(min_length=1, max_length=64, description=description)
