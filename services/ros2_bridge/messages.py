"""armscale's messages as ROS 2 messages (CDR, through ``rosbags``), and a ROS 2 goal back as armscale's.

* ``sensor_msgs/JointState`` from ``joint_state``: names from the robot model, positions in rad, effort the torque
  applied (N·m); velocity left empty, as the gateway does not measure it.
* ``geometry_msgs/InertiaStamped`` from the ``mass`` report: ``m`` the mass (kg), ``com`` the fitted centre of mass in
  the grasp frame (m; the grasp point when not fitted), ``frame_id`` the grasp frame. The inertia tensor is left
  zero: armscale does not estimate it (a point mass at ``com``).
* ``diagnostic_msgs/DiagnosticArray``: one status for the mass report (level by state, the human line as message,
  the report's fields as values) and one per service heartbeat.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from armscale.services.ros2_bridge.wire import TYPESTORE
from armscale.shared.report_text import human_line
from armscale.shared.schemas.heartbeat import Heartbeat
from armscale.shared.schemas.joint_state import JointState
from armscale.shared.schemas.report import MassReport

JOINT_STATE = "sensor_msgs/msg/JointState"
INERTIA_STAMPED = "geometry_msgs/msg/InertiaStamped"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

_T = TYPESTORE.types
_Time = _T["builtin_interfaces/msg/Time"]
_Header = _T["std_msgs/msg/Header"]
_Status = _T["diagnostic_msgs/msg/DiagnosticStatus"]
_KeyValue = _T["diagnostic_msgs/msg/KeyValue"]

OK, WARN, ERROR, STALE = 0, 1, 2, 3
"""diagnostic_msgs/DiagnosticStatus levels."""

REPORT_LEVEL = {"settled": OK, "no_object": OK, "estimating": OK, "moving": OK, "uncertain": WARN, "invalid": WARN}
HEALTH_LEVEL = {"ok": OK, "stopping": OK, "degraded": WARN, "safe_state": WARN, "error": ERROR}


def header(wall_time_s: float, frame_id: str = "") -> object:
    """A std_msgs/Header stamped ``wall_time_s`` (s since the UNIX epoch)."""
    sec = math.floor(wall_time_s)
    nanosec = min(round((wall_time_s - sec) * 1e9), 999_999_999)
    return _Header(stamp=_Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def joint_state(sample: JointState, names: Sequence[str], wall_time_s: float) -> bytes:
    message = _T[JOINT_STATE](
        header=header(wall_time_s), name=list(names), position=np.asarray(sample.q, dtype=np.float64),
        velocity=np.zeros(0, dtype=np.float64), effort=np.asarray(sample.tau, dtype=np.float64),
    )
    return bytes(TYPESTORE.serialize_cdr(message, JOINT_STATE))


def payload_inertia(report: MassReport, grasp_frame: str, grasp_offset: Sequence[float],
                    wall_time_s: float) -> bytes | None:
    """The report's mass and CoM; None when it has no mass (state ``invalid`` with nothing settled)."""
    if report.mass_kg is None:
        return None
    com = report.com_offset_m if report.com_offset_m is not None else list(grasp_offset)
    inertia = _T["geometry_msgs/msg/Inertia"](
        m=max(report.mass_kg, 0.0), com=_T["geometry_msgs/msg/Vector3"](x=com[0], y=com[1], z=com[2]),
        ixx=0.0, ixy=0.0, ixz=0.0, iyy=0.0, iyz=0.0, izz=0.0,
    )
    message = _T[INERTIA_STAMPED](header=header(wall_time_s, grasp_frame), inertia=inertia)
    return bytes(TYPESTORE.serialize_cdr(message, INERTIA_STAMPED))


def _values(fields: dict[str, object]) -> list[object]:
    return [_KeyValue(key=key, value="" if value is None else str(value)) for key, value in fields.items()]


def report_status(report: MassReport) -> object:
    fields = {
        "state": report.state, "mass_kg": report.mass_kg, "std_kg": report.std_kg, "from_settled": report.from_settled,
        "last_settled_kg": report.last_settled_kg, "stale": report.stale, "estimate_reason": report.estimate_reason,
        "low_kg": report.low_kg, "high_kg": report.high_kg,
        "catalog_match": report.catalog_match, "catalog_probability": report.catalog_probability,
    }
    return _Status(level=REPORT_LEVEL[report.state], name=f"armscale/{report.robot}/mass", message=human_line(report),
                   hardware_id=report.robot, values=_values(fields))


def heartbeat_status(robot: str, beat: Heartbeat, silent_s: float | None) -> object:
    """``silent_s``: how long past its 3 periods the service has been silent (STALE), or None while it beats."""
    if silent_s is not None:
        level, message = STALE, f"no heartbeat for {silent_s:.1f} s"
    else:
        level, message = HEALTH_LEVEL[beat.health], beat.health + (f": {beat.detail}" if beat.detail else "")
    fields = {"pid": beat.pid, "seq": beat.seq, "loop_rate_hz": round(beat.loop_rate_hz, 1), "host": beat.host,
              "period_s": beat.period_s}
    return _Status(level=level, name=f"armscale/{robot}/{beat.service}", message=message, hardware_id=robot,
                   values=_values(fields))


def goal_status(robot: str, level: int, message: str) -> object:
    return _Status(level=level, name=f"armscale/{robot}/goal", message=message[:200], hardware_id=robot, values=[])


def diagnostic_array(statuses: list[object], wall_time_s: float) -> bytes:
    message = _T[DIAGNOSTIC_ARRAY](header=header(wall_time_s), status=statuses)
    return bytes(TYPESTORE.serialize_cdr(message, DIAGNOSTIC_ARRAY))


class GoalMessageError(ValueError):
    """A JointState goal that cannot become an armscale goal; the message says why."""


def goal_positions(cdr: bytes, joint_names: Sequence[str]) -> list[float]:
    """Joint positions of a JointState goal, in the robot's joint order.

    With names, each of the robot's joints must be named once (any order); without, there must be one position
    per joint, in the robot's order. Limits are the controller's to check, as for every goal.
    """
    try:
        message = TYPESTORE.deserialize_cdr(cdr, JOINT_STATE)
    except Exception as e:  # rosbags raises assorted errors on truncated or foreign CDR
        raise GoalMessageError(f"not a sensor_msgs/JointState in CDR: {e}") from e
    positions = [float(p) for p in message.position]
    names = list(message.name)
    if not names:
        if len(positions) != len(joint_names):
            raise GoalMessageError(f"{len(positions)} positions without names; the arm has {len(joint_names)} joints")
        return positions
    if len(names) != len(positions):
        raise GoalMessageError(f"{len(names)} names but {len(positions)} positions")
    by_name = dict(zip(names, positions, strict=True))
    if len(by_name) != len(names) or set(by_name) != set(joint_names):
        raise GoalMessageError(f"names must be the arm's joints once each: {', '.join(joint_names)}; got "
                               f"{', '.join(names)}")
    return [by_name[name] for name in joint_names]
