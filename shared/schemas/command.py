"""``torque_command``: the controller's torque, stamped with the sample it answers."""

from __future__ import annotations

from pydantic import Field, field_validator

from armscale.shared.schemas.base import WireMessage, check_joint_count, joint_field


class TorqueCommand(WireMessage):
    """A torque for every joint, computed from the joint_state with ``answers_seq``."""

    KEY = "torque_command"
    answers_stamp: float = Field(ge=0, description="stamp of the joint_state this command answers, s.")
    answers_seq: int = Field(ge=0, description="seq of the joint_state this command answers.")
    tau: list[float] = joint_field("Joint torques, N·m.")
    payload_mass_kg: float = Field(
        default=0.0, ge=0, le=100,
        description="Mass the command's gravity compensation assumes in the gripper (at the robot's grasp "
        "point), kg: the gateway's hold carries it when commands stop. 0: none, or not known.",
    )

    q_desired: list[float] | None = Field(
        default=None, min_length=1, max_length=64,
        description="The trajectory's joint positions the command tracks at answers_stamp, rad (for logs and plots; "
        "the gateway ignores it). null: not sent.",
    )

    _lengths = field_validator("tau", "q_desired")(check_joint_count)
