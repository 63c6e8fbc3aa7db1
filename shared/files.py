"""Files whose contents change results or resume work (a tare, a calibration, the last goal): whole or not at all."""

from __future__ import annotations

import os
from pathlib import Path


def write_atomically(path: Path, data: bytes | str, folder_mode: int = 0o777) -> None:
    """Replace ``path`` with ``data`` (str: UTF-8), making its folder (``folder_mode``) if need be.

    Written beside it and renamed over it: a crash or a SIGKILL mid-write leaves the old file or the new
    one, never half of one.
    """
    path.parent.mkdir(mode=folder_mode, parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(partial, path)
