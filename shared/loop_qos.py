"""Zenoh QoS of the control loop's three keys: ``joint_state``, ``estimate/state`` and ``torque_command``.

Each is put once per sample and read by one process that is waiting for it, so a sample held back is a sample
late. ``express`` sends a message at once instead of batching it with the next ones; ``priority`` puts it
ahead of every other message (heartbeats, mass estimates, reports) on the links it shares with them, at the
router too; ``congestion_control = "drop"`` (Zenoh's default for a put) lets a congested link drop a sample
rather than block the loop: the next sample is one period away and supersedes it. ``bench/loop_latency.py
--qos`` measures each on its own.
"""

from __future__ import annotations

from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field

PRIORITIES: dict[str, zenoh.Priority] = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "interactive_low": zenoh.Priority.INTERACTIVE_LOW,
    "data_high": zenoh.Priority.DATA_HIGH,
    "data": zenoh.Priority.DATA,
    "data_low": zenoh.Priority.DATA_LOW,
    "background": zenoh.Priority.BACKGROUND,
}
CONGESTION: dict[str, zenoh.CongestionControl] = {
    "drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK,
}


class LoopQos(BaseModel):
    """``[zenoh.loop]``: how the loop's keys are put (the defaults are the fastest; Zenoh's own are express
    false, priority data, congestion_control drop)."""

    model_config = ConfigDict(extra="forbid")
    express: bool = Field(default=True, description="Send each loop message at once, never batched.")
    priority: Literal[
        "real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background"
    ] = Field(default="real_time", description="Zenoh priority of the loop's messages.")
    congestion_control: Literal["drop", "block"] = Field(
        default="drop", description="On a congested link: drop the sample (a newer one follows) or block the put."
    )

    def publisher_options(self) -> dict[str, Any]:
        """Keyword arguments of ``Session.declare_publisher`` for a loop key."""
        return {"express": self.express, "priority": PRIORITIES[self.priority],
                "congestion_control": CONGESTION[self.congestion_control]}
