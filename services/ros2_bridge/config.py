"""``[ros2]``: the ROS 2 bridge, off unless ``enabled``."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

ROS_NAME = r"^[A-Za-z][A-Za-z0-9_]{0,63}$"


class Ros2BridgeConfig(BaseModel):
    """How armscale shows up in a ROS 2 graph running on rmw_zenoh."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    enabled: bool = Field(default=False, description="Run the bridge (its own process under the supervisor).")
    domain_id: int = Field(default=0, ge=0, le=232, description="ROS_DOMAIN_ID of the ROS 2 graph to join.")
    namespace: str | None = Field(
        default=None, pattern=r"^(/[A-Za-z][A-Za-z0-9_]{0,63})+$",
        description="Namespace of the robot's topics, e.g. /justina; default: /<robot>. /diagnostics stays global.",
    )
    node_name: str = Field(default="armscale_bridge", pattern=ROS_NAME, description="The bridge's ROS node name.")
    joint_state_rate_hz: float = Field(
        default=50.0, gt=0, le=1000,
        description="Most JointState messages per second on <namespace>/joint_states (every sample at 250 or more).",
    )
    diagnostics_period_s: float = Field(
        default=1.0, ge=0.1, le=60,
        description="Period of /diagnostics, s (also sent at once on a report state change).",
    )
    goal_timeout_s: float = Field(
        default=10.0, gt=0, le=600,
        description="How long a goal from ROS is asked of the controller until answered, s.",
    )
    depth: int = Field(default=10, ge=1, le=1000, description="KEEP_LAST depth the liveliness tokens announce.")
