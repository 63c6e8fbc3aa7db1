"""Heartbeats without a network: the publisher's rate limit and loop rate, the tracker, the schema, and what
the reporter and the controller make of an estimator that stalls or comes back."""

from __future__ import annotations

import logging
import os
import socket
from dataclasses import dataclass, field

import numpy as np
import pytest

from armscale.services.controller.pd_gravity import PDGravityController
from armscale.services.controller.service import PAYLOAD_HOLD_S, ControllerService, ControllerServiceConfig
from armscale.services.reporter.reporter import Reporter, ReporterConfig
from armscale.shared.heartbeat import (
    DETAIL_MAX_CHARS,
    HeartbeatConfig,
    HeartbeatPublisher,
    HeartbeatTracker,
    LocalBeats,
    read_local_beats,
)
from armscale.shared.keys import Keys
from armscale.shared.profiles import TRACKING_GAINS, load_profile, load_robot
from armscale.shared.schemas.codec import decode, encode
from armscale.shared.schemas.estimate import MassEstimate, StateEstimate
from armscale.shared.schemas.heartbeat import Heartbeat
from armscale.shared.service import ServiceContext

KEYS = Keys("justina")


@dataclass
class FakePublisher:
    key: str
    sent: list[bytes] = field(default_factory=list)
    undeclared: bool = False

    def put(self, payload: bytes) -> None:
        assert not self.undeclared
        self.sent.append(payload)

    def undeclare(self) -> None:
        self.undeclared = True


class FakeSession:
    def __init__(self) -> None:
        self.publishers: list[FakePublisher] = []

    def declare_publisher(self, key: str) -> FakePublisher:
        self.publishers.append(FakePublisher(key))
        return self.publishers[-1]


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _beats(publisher: FakePublisher) -> list[Heartbeat]:
    return [decode(payload, Heartbeat) for payload in publisher.sent]


def test_beats_once_per_period_with_the_measured_loop_rate() -> None:
    session, clock = FakeSession(), Clock()
    heartbeat = HeartbeatPublisher(session, KEYS, "estimator", 0.1, clock=clock)  # type: ignore[arg-type]
    assert session.publishers[0].key == "armscale/justina/heartbeat/estimator"
    assert heartbeat.poll_s == pytest.approx(0.05)
    published = []
    for _ in range(250):  # one second of a 250 Hz loop
        published.append(heartbeat.beat())
        clock.now += 0.004
    beats = _beats(session.publishers[0])
    assert sum(published) == len(beats)
    assert 10 <= len(beats) <= 11  # the first at once, then one per 0.1 s
    assert [b.seq for b in beats] == list(range(len(beats)))
    assert {b.pid for b in beats} == {os.getpid()} and {b.health for b in beats} == {"ok"}
    assert {b.host for b in beats} == {socket.gethostname()[:64]}
    assert beats[0].loop_rate_hz == 0.0  # nothing measured yet
    assert all(b.loop_rate_hz == pytest.approx(250, rel=0.05) for b in beats[1:])


def test_a_health_change_is_published_at_once_and_close_says_stopping() -> None:
    session, clock = FakeSession(), Clock()
    with HeartbeatPublisher(session, KEYS, "controller", 0.5, clock=clock) as heartbeat:  # type: ignore[arg-type]
        assert heartbeat.beat()
        clock.now += 0.01
        assert not heartbeat.beat()
        assert heartbeat.beat("degraded", "x" * 500)
        clock.now += 0.01
        assert not heartbeat.beat("degraded", "x" * 500)
    publisher = session.publishers[0]
    beats = _beats(publisher)
    assert [b.health for b in beats] == ["ok", "degraded", "stopping"]
    assert len(beats[1].detail) == DETAIL_MAX_CHARS
    assert publisher.undeclared


def test_beats_go_down_the_supervisors_pipe_too() -> None:
    """What the supervisor judges a child by: the same beats, framed on a local pipe, until the child closes it."""
    session, clock = FakeSession(), Clock()
    read_end, write_end = os.pipe()
    with HeartbeatPublisher(session, KEYS, "gateway", 0.1, clock=clock,  # type: ignore[arg-type]
                            local=LocalBeats(write_end)) as heartbeat:
        for _ in range(3):
            heartbeat.beat()
            clock.now += 0.11
    received: list[bytes] = []
    with os.fdopen(read_end, "rb", buffering=0) as stream:
        read_local_beats(stream, received.append)  # returns at end of file: the writer closed its end
    assert received == session.publishers[0].sent
    assert [decode(p, Heartbeat).health for p in received] == ["ok", "ok", "ok", "stopping"]


class _Info:
    def __init__(self, routers: list[str]) -> None:
        self.routers = routers

    def routers_zid(self) -> list[str]:
        return self.routers


def test_a_client_without_its_router_says_so() -> None:
    session, clock = FakeSession(), Clock()
    session.info = _Info([])  # type: ignore[attr-defined]
    heartbeat = HeartbeatPublisher(session, KEYS, "gateway", 0.1, clock=clock,  # type: ignore[arg-type]
                                   watch_router=True)
    heartbeat.beat("safe_state", "watchdog")
    session.info.routers = ["router"]  # type: ignore[attr-defined]
    clock.now += 0.1
    heartbeat.beat()
    beats = _beats(session.publishers[0])
    assert (beats[0].health, beats[0].detail) == ("safe_state", "router unreachable; watchdog")
    assert (beats[1].health, beats[1].detail) == ("ok", "")


def test_heartbeat_schema_is_strict() -> None:
    good = Heartbeat(service="gateway", pid=12, seq=0, period_s=0.1, loop_rate_hz=250.0, health="ok")
    assert decode(encode(good), Heartbeat) == good
    raw = good.model_dump()
    for bad in ({"health": "fine"}, {"service": "Gate way"}, {"period_s": 0.0}, {"pid": 0}, {"extra": 1},
                {"detail": "x" * 201}):
        with pytest.raises(ValueError):
            Heartbeat.model_validate({**raw, **bad})
    with pytest.raises(ValueError, match="key segment"):
        KEYS.heartbeat("a/b")
    assert KEYS.heartbeat("*") == "armscale/justina/heartbeat/*"
    # A supervisor per computer: its host is in the key, made safe for one (no '/', '*', '$', '?', '#').
    assert KEYS.supervisor_heartbeat("arm-pc.local") == "armscale/justina/heartbeat/supervisor/arm-pc.local"
    assert KEYS.supervisor_heartbeat("a/b*c") == "armscale/justina/heartbeat/supervisor/a_b_c"
    assert KEYS.supervisor_heartbeat("") == "armscale/justina/heartbeat/supervisor/unknown"


@dataclass
class FakeSample:
    key_expr: str
    payload: FakePayload


@dataclass
class FakePayload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


def test_tracker_keeps_the_newest_beat_per_service_and_drops_garbage() -> None:
    clock = Clock()
    tracker = HeartbeatTracker(KEYS, clock=clock)
    assert tracker.key_expr == "armscale/justina/heartbeat/*"
    beat = Heartbeat(service="reporter", pid=7, seq=3, period_s=0.1, loop_rate_hz=99.0, health="ok")
    tracker.on_sample(FakeSample("armscale/justina/heartbeat/reporter", FakePayload(encode(beat))))  # type: ignore[arg-type]
    seen = tracker.latest("reporter")
    assert seen is not None and seen.heartbeat == beat and seen.received_at == clock.now
    assert tracker.latest("estimator") is None
    # a beat on someone else's key is not theirs; garbage is dropped and counted
    tracker.on_sample(FakeSample("armscale/justina/heartbeat/estimator", FakePayload(encode(beat))))  # type: ignore[arg-type]
    assert tracker.latest("estimator") is None
    tracker.on_sample(FakeSample("armscale/justina/heartbeat/gateway", FakePayload(b"\xc1")))  # type: ignore[arg-type]
    assert tracker.latest("gateway") is None and tracker.rejected == 2
    # and garbage never displaces a service's last good beat (else one bad message gets it killed as stalled)
    clock.now += 0.05
    for garbage in (b"\xc1", b"", encode(beat)[:-1]):
        tracker.on_sample(FakeSample("armscale/justina/heartbeat/reporter", FakePayload(garbage)))  # type: ignore[arg-type]
    seen_after = tracker.latest("reporter")
    assert seen_after == seen and tracker.rejected == 5


H = 0.004


def _feed(reporter: Reporter, start: int, count: int, mass: float | None, reason: str, wall0: float = 0.0,
          stamp0: float = 0.0) -> int:
    for k in range(start, start + count):
        reporter.update(MassEstimate(stamp=stamp0 + k * H, seq=k, mass_kg=mass, std_kg=0.002, reason=reason,
                                     method="lsq"), wall_time=wall0 + k * H)
    return start + count


def _beat(pid: int, health: str = "ok") -> Heartbeat:
    return Heartbeat(service="estimator", pid=pid, seq=0, period_s=0.1, loop_rate_hz=250.0, health=health)


def test_reporter_keeps_the_settled_value_stale_across_an_estimator_stall_and_restart() -> None:
    reporter = Reporter("justina", ReporterConfig(stale_after_s=0.5), stall_periods=3)
    reporter.estimator_heartbeat(_beat(100), 0.0)
    k = _feed(reporter, 0, 200, 0.25, "still")
    reporter.estimator_heartbeat(_beat(100), k * H)
    settled = reporter.report(k * H)
    assert settled.state == "settled" and settled.last_settled_kg == 0.25 and not settled.stale
    # Heartbeat silent for over 3 periods: invalid within 0.3 s, sooner than the 0.5 s estimate timeout.
    stalled = reporter.report(k * H + 0.35)
    assert stalled.state == "invalid" and stalled.stale
    assert stalled.mass_kg == 0.25 and stalled.from_settled and stalled.last_settled_kg == 0.25
    assert stalled.settled_age_s == pytest.approx(0.35, abs=0.01)
    # A new estimator process: estimating from scratch, the old value kept and still marked stale.
    wall = k * H + 3.0
    reporter.estimator_heartbeat(_beat(200), wall)
    k2 = _feed(reporter, k, 50, None, "settling", wall0=3.0)
    again = reporter.report(wall + 50 * H)
    assert again.state == "estimating" and again.stale and again.last_settled_kg == 0.25
    k3 = _feed(reporter, k2, 200, 0.26, "still", wall0=3.0)
    reporter.estimator_heartbeat(_beat(200), 3.0 + k3 * H)
    resettled = reporter.report(3.0 + k3 * H)
    assert resettled.state == "settled" and not resettled.stale and resettled.last_settled_kg == 0.26


def test_reporter_takes_a_stopping_estimator_as_an_outage_at_once() -> None:
    reporter = Reporter("justina", ReporterConfig())
    k = _feed(reporter, 0, 200, 0.25, "still")
    reporter.estimator_heartbeat(_beat(100, "stopping"), k * H)
    report = reporter.report(k * H)
    assert report.state == "invalid" and report.stale and report.mass_kg == 0.25


def _controller_service(**config: str) -> ControllerService:
    profile = load_profile("justina")
    context = ServiceContext(None, Keys("justina"), profile, load_robot(profile),  # type: ignore[arg-type]
                             HeartbeatConfig(), 250.0, logging.getLogger("test"))
    return ControllerService(context, ControllerServiceConfig(**config))


@pytest.fixture(scope="module")
def controller() -> ControllerService:
    return _controller_service()


def _state(seq: int, q: np.ndarray, payload: float = 0.0) -> StateEstimate:
    return StateEstimate(stamp=seq * H, seq=seq, q=q.tolist(), dq=[0.0] * len(q), payload_mass_kg=payload)


@pytest.mark.parametrize("kind", ["tracking", "paper"])
def test_controller_replans_from_the_estimated_pose_after_a_gap(kind: str) -> None:
    controller = _controller_service(controller=kind)
    robot = controller.robot
    goal = np.array(load_profile("justina").grasp_pose)
    q = goal.copy()
    controller._pending_goal = goal
    for seq in range(10):  # at the goal, carrying a confidently known 0.25 kg
        controller._command(_state(seq, q, payload=0.25), now=seq * H)
    held = controller._command(_state(10, q, payload=0.25), now=10 * H)
    # The estimator restarts 2 s later from a sagged pose, knowing no payload yet.
    sagged = goal + 0.2
    first = controller._command(_state(500, sagged), now=2.0)
    assert controller.resumes == 1
    # No step: the new trajectory starts where the arm is, so the feedback adds nothing (the tracking controller's
    # integral took nothing up at the goal), and the payload is still held.
    pd_free = robot.gravity_torque(sagged) - 0.25 * robot.payload_gravity_regressor(
        sagged, controller.controller.grasp.frame, controller.controller.grasp.offset)
    np.testing.assert_allclose(first.tau, np.clip(pd_free, -robot.effort_limit, robot.effort_limit), atol=1e-9)
    feedback = controller.controller
    # What the feedback would have added for the 0.2 rad had the trajectory started at the old goal.
    stiff = feedback.kp * 0.2 if isinstance(feedback, PDGravityController) else feedback.inertia(sagged, 0.25) @ (
        TRACKING_GAINS[0] * feedback.omega**2 * 0.2)
    assert np.max(np.abs(np.array(first.tau) - np.array(held.tau))) < np.max(np.abs(stiff))
    np.testing.assert_allclose(controller.trajectory.q1, goal)
    # Without a confident payload for PAYLOAD_HOLD_S, the estimator's zero is believed.
    steps = round(PAYLOAD_HOLD_S / 0.05) + 2
    for i in range(1, steps):  # 20 Hz: no gap, so no new resume
        controller._command(_state(500 + i, sagged), now=2.0 + 0.05 * i)
        assert controller._payload_kg == (0.25 if 0.05 * i < PAYLOAD_HOLD_S else 0.0)
    assert controller.resumes == 1


def test_controller_sees_a_jump_as_a_resume(controller: ControllerService) -> None:
    q = np.array(load_profile("justina").grasp_pose)
    controller._command(_state(900, q), now=29.6)  # holding the pose it was given
    before = controller.resumes
    controller._command(_state(1000, q), now=30.0)
    assert controller.resumes == before + 1  # a gap in samples and in wall time
    controller._command(_state(1001, q), now=30.004)
    controller._command(_state(1002, q + 0.1), now=30.008)
    assert controller.resumes == before + 2
    controller._command(_state(1003, q + 0.1), now=30.012)
    assert controller.resumes == before + 2
