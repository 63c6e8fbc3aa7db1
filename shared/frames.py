"""Frame names as a user means them, and the URDF features an arm chain cannot have.

A URDF gives Pinocchio one frame per link (``BODY``) and one per joint (``JOINT`` for a moving joint,
``FIXED_JOINT`` for a fixed one), and a link and a joint may share a name (the Unitree Z1's
``gripperStator`` is both). Such a name resolves to, in this order of preference:

1. the frame of the type asked for (``--base-type``/``--tip-type``: ``body``, ``joint``, ``fixed``), if given;
2. else the **link** (``BODY``): what ROS tools, tf and MoveIt mean by a frame name;
3. else the fixed joint's frame, then the moving joint's, then an operational or sensor frame.

A name no frame has is answered with the closest names the URDF does have (all of them, if none is
close). Pinocchio itself cannot reduce a model with shared names (``buildReducedModel`` looks frames
up by name alone), so before the chain is cut out, :func:`make_names_unique` leaves each name on the
frame it means and renames the others ``name#type`` (``tool#fixed``).
"""

from __future__ import annotations

import difflib
import xml.etree.ElementTree as ET
from pathlib import Path

import pinocchio as pin

FRAME_TYPES: dict[str, pin.FrameType] = {
    "body": pin.FrameType.BODY,
    "fixed": pin.FrameType.FIXED_JOINT,
    "joint": pin.FrameType.JOINT,
    "op": pin.FrameType.OP_FRAME,
    "sensor": pin.FrameType.SENSOR,
}
"""The ``--base-type``/``--tip-type`` values, by Pinocchio frame type."""
PREFERENCE: tuple[pin.FrameType, ...] = tuple(FRAME_TYPES.values())
"""Which frame a shared name means when no type is asked for: the first type in this order that has it."""
TYPE_NAMES = {value: key for key, value in FRAME_TYPES.items()}


class FrameError(ValueError):
    """A frame name that names no frame, or a frame type it does not have; one line."""


def resolve_frame(model: pin.Model, name: str, frame_type: str | None = None) -> int:
    """The id of the frame ``name`` of ``model`` means, by the rule above.

    Args:
        model: the Pinocchio model whose frames are searched.
        name: the frame's name.
        frame_type: one of :data:`FRAME_TYPES`' keys, or None for the default preference.
    """
    if frame_type is not None and frame_type not in FRAME_TYPES:
        raise FrameError(f"unknown frame type '{frame_type}' (one of {', '.join(FRAME_TYPES)})")
    matches = [i for i, frame in enumerate(model.frames) if frame.name == name]
    if not matches:
        names = [frame.name for frame in model.frames]
        close = difflib.get_close_matches(name, sorted(set(names)), n=5, cutoff=0.5)
        hint = f"close matches: {', '.join(close)}" if close else f"frames: {names}"
        raise FrameError(f"frame '{name}' is not in the URDF ({hint})")
    types = {model.frames[i].type: i for i in reversed(matches)}  # the first frame of each type
    if frame_type is not None:
        wanted = FRAME_TYPES[frame_type]
        if wanted not in types:
            found = ", ".join(TYPE_NAMES.get(t, str(t)) for t in types)
            raise FrameError(f"frame '{name}' has no {frame_type} frame (it is: {found})")
        return types[wanted]
    return next(types[t] for t in PREFERENCE if t in types)


def mimic_joints(urdf_path: Path) -> dict[str, str]:
    """The URDF's mimic joints: {joint name: the joint it mimics}. Pinocchio reads them as free joints."""
    try:
        root = ET.parse(urdf_path).getroot()
    except (ET.ParseError, OSError):
        return {}  # Pinocchio's own parser reports what is wrong with the file
    return {
        joint.get("name", ""): mimic.get("joint", "")
        for joint in root.iter("joint")
        if (mimic := joint.find("mimic")) is not None
    }


def make_names_unique(model: pin.Model, meant: dict[str, int]) -> None:
    """Rename, in place, every frame whose name another frame shares, but the one the name means:
    ``meant[name]`` if given, else the default preference's; the others become ``name#type`` (``#k`` added
    where two of one type share it)."""
    groups: dict[str, list[int]] = {}
    for i, frame in enumerate(model.frames):
        groups.setdefault(frame.name, []).append(i)
    for name, ids in groups.items():
        if len(ids) < 2:
            continue
        keep = meant.get(name, resolve_frame(model, name))
        for k, i in enumerate(i for i in ids if i != keep):
            frame = model.frames[i]
            frame.name = f"{name}#{TYPE_NAMES.get(frame.type, 'frame')}" + (f"#{k}" if k else "")
            model.frames[i] = frame
