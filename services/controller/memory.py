"""The last accepted goal, kept where a restarted controller finds it again.

Nothing else in the stack keeps a goal: a client that put one may be long gone (``armscale goal``
exits once answered), and the controller's own memory dies with it. So the controller writes every
goal it accepts to a file, and a new controller process resumes it.

The file is named after the Zenoh router the session is linked to and the supervisor's run (``RUN_ENV``).
A router's id is new each time it starts, and so is a run, so a controller restarted under the same running
stack resumes the goal, while a stack started later (a new router, or a new run on a shared router such as a
ROS 2 ``rmw_zenohd`` that outlives it) begins by holding the arm where it is: an arm must not set off, unasked,
to where someone sent it in an earlier run. Without a router (peer mode) nothing is kept.
"""

from __future__ import annotations

from pathlib import Path

import zenoh

from armscale.shared.files import write_atomically
from armscale.shared.schemas.codec import DecodeError, decode, encode
from armscale.shared.schemas.requests import Goal


class GoalMemory:
    """Stores and loads one goal at ``path``; with no path, stores nothing and loads nothing."""

    def __init__(self, path: Path | None) -> None:
        self.path = path

    @classmethod
    def of_router(cls, folder: Path, robot: str, session: zenoh.Session, run: str | None = None) -> GoalMemory:
        routers = [str(zid) for zid in session.info.routers_zid()]
        suffix = f"-{run}" if run else ""
        return cls(folder / f"{robot}-{routers[0]}{suffix}.goal" if routers else None)

    def load(self, n_joints: int) -> Goal | None:
        """The stored goal; None when there is none, or it is unreadable (then the arm holds, as on a fresh start)."""
        if self.path is None:
            return None
        try:
            return decode(self.path.read_bytes(), Goal, n_joints)
        except (OSError, DecodeError):
            return None

    def store(self, goal: Goal) -> None:
        """Replace the stored goal; a SIGKILL mid-way leaves the old file or the new one, never half of one."""
        if self.path is None:
            return
        write_atomically(self.path, encode(goal), folder_mode=0o700)
