"""What a test needs of the machine: a skip on a developer's machine, a failure in CI.

A test that needs root, network namespaces or real-time priority skips where they are missing, and a skip
in CI would hide that a promise (docs/safety.md) went unchecked. ``.ci/run`` exports ``CI=1`` (CI itself
sets ``CI=true``); there such a test fails, naming what is missing.
"""

from __future__ import annotations

import os

import pytest

IN_CI = os.environ.get("CI", "") not in ("", "0", "false")


def require(condition: bool, what: str) -> None:
    """Go on if ``condition``; otherwise skip the test, or fail it under CI, saying it needs ``what``."""
    __tracebackhide__ = True  # a skip is reported at the caller's line, the test's, not here
    if condition:
        return
    if IN_CI:
        pytest.fail(f"needs {what}, which this machine lacks; under CI=1 this test must run, not skip",
                    pytrace=False)
    pytest.skip(f"needs {what}")


REALTIME = "real-time priority (SCHED_FIFO, CAP_SYS_NICE)"


def realtime_permitted() -> bool:
    """Whether this process may take SCHED_FIFO (it is left on the normal scheduler either way)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True
