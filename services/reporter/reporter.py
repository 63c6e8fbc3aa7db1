"""From per-sample estimates to the report other subsystems ask for.

States:

* ``settled``: the arm is still and, over the last ``settle_window_s``, every estimate stayed within
  2σ (σ the newest estimate's, floored at 1 g) of the window's mean. The value is the newest.
* ``no_object``: settled at a mass within max(no_object_kg, 3σ) of zero.
* ``estimating``: still, or between valid estimates, but not settled yet.
* ``moving``: the arm moves; ``mass_kg`` is the last settled value if there is one (``from_settled``).
* ``invalid``: nothing usable: no estimate yet, a stale estimator, or a pose where the weight
  cannot be felt (``ill_conditioned``).

A grasp or release the estimator detects becomes one :class:`PayloadEvent` (see :meth:`take_events`)
and forgets the settled value: it was the mass of what the gripper no longer holds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from deploy.config import ReporterConfig
from services.reporter.catalog import best_match
from shared.schemas.estimate import MassEstimate
from shared.schemas.event import PayloadEvent
from shared.schemas.report import MassReport, ReportState

STD_FLOOR_KG = 0.001


@dataclass
class _Settled:
    mass_kg: float
    std_kg: float | None
    stamp: float


class Reporter:
    def __init__(self, robot: str, config: ReporterConfig) -> None:
        self.robot = robot
        self.config = config
        self._window: deque[tuple[float, float]] = deque()
        self._latest: MassEstimate | None = None
        self._latest_wall: float | None = None
        self._state: ReportState = "invalid"
        self._settled: _Settled | None = None
        self._changes_seen: int | None = None
        self._event_pending = False
        self._events: list[PayloadEvent] = []

    def take_events(self) -> list[PayloadEvent]:
        events, self._events = self._events, []
        return events

    def update(self, estimate: MassEstimate, wall_time: float) -> None:
        if self._latest is not None and estimate.stamp < self._latest.stamp:
            self._window.clear()  # the gateway restarted: its clock began again
        self._track_changes(estimate)
        self._latest, self._latest_wall = estimate, wall_time
        reason = estimate.reason
        if reason == "moving":
            self._window.clear()
            self._state = "moving"
        elif reason == "still" and estimate.mass_kg is not None:
            self._state = self._still(estimate)
        elif reason in ("ill_conditioned", "theta_threshold", "speed_gate"):
            self._window.clear()
            self._state = "moving" if reason == "speed_gate" else "invalid"
        else:
            self._state = "estimating"

    def _track_changes(self, estimate: MassEstimate) -> None:
        seen = self._changes_seen
        self._changes_seen = estimate.payload_changes
        if seen is not None and estimate.payload_changes > seen:
            # Detected: what the gripper held is gone now; the event follows once the new mass is known.
            self._settled = None
            self._window.clear()
            self._event_pending = True
        before, after = estimate.change_from_kg, estimate.change_to_kg
        if not self._event_pending or before is None or after is None:
            return
        self._event_pending = False
        # "Nothing" on one side is judged against the size of the step: the quarter-second estimate
        # after it is good to a few grams, not to the 10 g of the settled no_object test.
        empty = max(self.config.no_object_kg, 0.2 * max(abs(before), abs(after)))
        kind = "release" if abs(after) <= empty else ("grasp" if abs(before) <= empty else "change")
        self._events.append(PayloadEvent(robot=self.robot, stamp=estimate.stamp, kind=kind,
                                         mass_before_kg=before, mass_after_kg=after))

    def _still(self, estimate: MassEstimate) -> ReportState:
        assert estimate.mass_kg is not None
        window = self._window
        window.append((estimate.stamp, estimate.mass_kg))
        while window and window[0][0] < estimate.stamp - self.config.settle_window_s:
            window.popleft()
        span = window[-1][0] - window[0][0]
        masses = [m for _, m in window]
        mean = sum(masses) / len(masses)
        sigma = max(estimate.std_kg or 0.0, STD_FLOOR_KG)
        stable = span >= 0.98 * self.config.settle_window_s and all(abs(m - mean) <= 2 * sigma for m in masses)
        if not stable:
            return "estimating"
        self._settled = _Settled(estimate.mass_kg, estimate.std_kg, estimate.stamp)
        if abs(estimate.mass_kg) <= max(self.config.no_object_kg, 3 * sigma):
            return "no_object"
        return "settled"

    def report(self, wall_time: float) -> MassReport:
        latest = self._latest
        stale = latest is None or self._latest_wall is None or wall_time - self._latest_wall > self.config.stale_after_s
        state: ReportState = "invalid" if stale else self._state
        settled = self._settled
        use_settled = settled is not None and state in ("moving", "settled", "no_object", "invalid")
        if use_settled and settled is not None:
            mass, std = settled.mass_kg, settled.std_kg
        else:
            mass = latest.mass_kg if latest is not None else None
            std = latest.std_kg if latest is not None else None
        match = None
        if mass is not None and state in ("settled", "estimating", "moving", "invalid"):
            match = best_match(mass, std if std is not None else math.inf, self.config.catalog,
                               self.config.max_payload_kg, self.config.min_match_probability)
        return MassReport(
            catalog_match=None if match is None else match.name,
            catalog_probability=None if match is None else round(match.probability, 4),
            robot=self.robot,
            stamp=latest.stamp if latest is not None else 0.0,
            state=state,
            mass_kg=mass,
            std_kg=std,
            from_settled=use_settled and state != "settled" and state != "no_object",
            settled_stamp=settled.stamp if settled is not None else None,
            estimate_reason=latest.reason if latest is not None else "none",
        )
