"""Goals are answered, carried out when the controller comes up late, and resumed by a restarted controller.

One stack for the module, over loopback Zenoh with a lock-step sim gateway; the tests run in file order
(the first needs the controller not up yet).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from stack_helpers import GRASP_POSE, free_port, plain_session, stack_config
from test_secure import _shipped, repo_with_secrets, secrets  # noqa: F401  (fixtures, by name)

from armscale.deploy.client import SERVICES, StackClient
from armscale.deploy.supervisor import Supervisor
from armscale.services.controller.memory import GoalMemory
from armscale.shared.schemas.codec import decode
from armscale.shared.schemas.requests import Goal, GoalResult, SimPayloadResult
from armscale.shared.zenoh_session import open_session

ARMSCALE = Path(sys.executable).parent / "armscale"
AT_GOAL_RAD = 0.03
"""Every joint this close to the goal: arrived (PD + gravity with the payload settles well inside it)."""
STARTUP_S = 60.0  # every service's imports and model building, loaded machine
MOVE_S = 30.0  # a few seconds of quintic, in lock-step on a loaded machine
SECOND_GOAL = [0.4, 0.1, 0.1, 0.3, 0.1, 0.6, -0.3]
"""The grasp pose with the elbow 0.7 rad more open: a move of 1.4 s at the default mean speed."""


def _wait(predicate: Callable[[], object], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout_s} s")


@dataclass
class Stack:
    supervisor: Supervisor
    session: zenoh.Session
    client: StackClient
    port: int
    joint_states: zenoh.Subscriber

    def q(self) -> np.ndarray:
        """The arm's newest measured pose (joint_state), waiting for one if none came since the last call."""
        newest = None
        while (sample := self.joint_states.try_recv()) is not None:
            newest = sample
        if newest is None:
            newest = self.joint_states.recv()
        return np.array(msgpack.unpackb(newest.payload.to_bytes())["q"])

    def at(self, goal: list[float]) -> bool:
        return float(np.max(np.abs(self.q() - np.array(goal)))) < AT_GOAL_RAD


@pytest.fixture(scope="module")
def stack() -> Iterator[Stack]:
    port = free_port()
    with Supervisor(stack_config(port, initial_payload_kg=0.25), log_sink=lambda line: None) as supervisor, \
            plain_session(port) as session:
        joint_states = session.declare_subscriber("armscale/justina/joint_state", zenoh.handlers.RingChannel(8))
        yield Stack(supervisor, session, StackClient(session, "justina"), port, joint_states)
        joint_states.undeclare()


def test_a_goal_sent_before_the_controller_is_up_is_carried_out(stack: Stack) -> None:
    assert "controller" not in stack.client.alive_services(), "the controller came up too soon for this test"
    result = stack.client.send_goal(GRASP_POSE, timeout_s=STARTUP_S)
    assert result.accepted and result.reason == "", result
    stack.client.wait_for(SERVICES, timeout_s=STARTUP_S)
    _wait(lambda: stack.at(GRASP_POSE), MOVE_S, "at the goal sent before the controller was up")


def test_a_restarted_controller_returns_to_the_last_goal(stack: Stack) -> None:
    stack.client.wait_for(SERVICES, timeout_s=STARTUP_S)
    _wait(lambda: stack.at(GRASP_POSE), MOVE_S, "at the first goal")
    heard: list[dict] = []
    subscriber = stack.session.declare_subscriber(
        "armscale/justina/goal/current", lambda sample: heard.append(msgpack.unpackb(sample.payload.to_bytes())))
    result = stack.client.send_goal(SECOND_GOAL, timeout_s=10)
    assert result.accepted and result.duration_s is not None and result.duration_s > 1.0, result
    # The current goal is latched: a late joiner asks, and a subscriber hears each change.
    current = stack.client.current_goal()
    assert current.origin == "accepted" and current.q == SECOND_GOAL, current
    _wait(lambda: {"v": 1, "q": SECOND_GOAL, "origin": "accepted"} in heard, 5, "the change heard")
    # Killed mid-way: a controller that forgot the goal would hold the arm short of it.
    _wait(lambda: float(np.max(np.abs(stack.q() - np.array(GRASP_POSE)))) > 0.1, MOVE_S, "on the way")
    old = stack.supervisor.pids()["controller"]
    assert old is not None
    os.kill(old, signal.SIGKILL)
    assert not stack.at(SECOND_GOAL)
    _wait(lambda: stack.supervisor.pids()["controller"] not in (None, old), 10, "controller restarted")
    _wait(lambda: stack.at(SECOND_GOAL), STARTUP_S + MOVE_S, "back on the way to the last goal, and there")
    assert stack.supervisor.last_exit_codes["controller"] == -signal.SIGKILL
    resumed = stack.client.current_goal()
    assert resumed.origin == "resumed" and resumed.q == SECOND_GOAL, resumed
    _wait(lambda: any(h["origin"] == "resumed" for h in heard), 5, "the restarted controller's goal heard")
    subscriber.undeclare()


def test_a_wrong_length_goal_is_rejected_with_the_reason(stack: Stack) -> None:
    stack.client.wait_for(SERVICES, timeout_s=STARTUP_S)
    replies = stack.session.get("armscale/justina/goal", payload=msgpack.packb({"q": [0.1, 0.2]}), timeout=10)
    (result,) = [decode(bytes(r.ok.payload.to_bytes()), GoalResult) for r in replies if r.ok is not None]
    assert not result.accepted and "has 2 values, the robot has 7 joints" in result.reason


def _cli(*args: str, port: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(ARMSCALE), *args, "--connect", f"tcp/127.0.0.1:{port}"], capture_output=True,
                          text=True, timeout=60)


def test_armscale_goal_prints_the_rejection_and_exits_1_or_prints_accepted(stack: Stack) -> None:
    stack.client.wait_for(SERVICES, timeout_s=STARTUP_S)
    rejected = _cli("goal", *["9"] * 7, port=stack.port)
    assert rejected.returncode == 1, rejected
    assert "goal rejected: goal outside the joint limits at joints [1, 2, 3, 4, 5, 6, 7]" in rejected.stdout
    accepted = _cli("goal", *map(str, GRASP_POSE), port=stack.port)
    assert accepted.returncode == 0, accepted
    assert accepted.stdout.startswith("goal accepted"), accepted
    as_json = _cli("goal", *["9"] * 7, "--json", port=stack.port)
    assert as_json.returncode == 1, as_json
    assert '"accepted": false' in as_json.stdout
    _wait(lambda: stack.at(GRASP_POSE), MOVE_S, "at the accepted goal, the rejected ones ignored")


def test_armscale_mass_prints_one_human_line_and_json_with_json(stack: Stack) -> None:
    stack.client.wait_for(SERVICES, timeout_s=STARTUP_S)
    human = _cli("mass", port=stack.port)
    assert human.returncode == 0, human
    (line,) = human.stdout.splitlines()
    assert " kg" in line or line.startswith("no valid estimate"), line
    assert not line.startswith("{")
    report = json.loads(_cli("mass", "--json", port=stack.port).stdout)
    assert report["robot"] == "justina" and report["state"] in ("settled", "estimating", "moving", "no_object",
                                                                "uncertain", "invalid")


def test_armscale_payload_prints_the_sim_gateways_answer_and_a_bad_request_is_rejected(stack: Stack) -> None:
    stack.client.wait_for(SERVICES, timeout_s=STARTUP_S)
    sent = _cli("payload", "0.25", port=stack.port)
    assert sent.returncode == 0, sent
    assert sent.stdout == "payload accepted: the simulated arm now holds 0.25 kg\n"
    released = _cli("payload", "0", port=stack.port)
    assert released.returncode == 0 and released.stdout == "payload accepted: the simulated arm now holds nothing " \
        "(released)\n", released
    replies = stack.session.get("armscale/justina/sim/payload", payload=msgpack.packb({"mass_kg": -1.0}), timeout=10)
    (result,) = [decode(bytes(r.ok.payload.to_bytes()), SimPayloadResult) for r in replies if r.ok is not None]
    assert not result.accepted and "mass_kg" in result.reason and result.mass_kg is None


@pytest.mark.usefixtures("repo_with_secrets")
def test_a_hardened_planner_gets_its_goals_answered_without_seeing_the_services() -> None:
    """The planner may not list the services (liveliness): it sends at once, answered once the controller is up."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    main, arm, planner = (_shipped(f"{name}.toml", endpoint) for name in ("main", "arm", "planner"))
    with Supervisor(main, log_sink=lambda line: None), Supervisor(arm, log_sink=lambda line: None), \
            open_session(planner.zenoh) as planner_session:
        client = StackClient(planner_session, "justina")
        rejected = client.send_goal([9.0] * 7, timeout_s=STARTUP_S)
        assert not rejected.accepted and "outside the joint limits" in rejected.reason
        accepted = client.send_goal(GRASP_POSE, timeout_s=10)
        assert accepted.accepted, accepted


def test_the_goal_memory_keeps_the_last_goal_and_forgets_what_it_cannot_read(tmp_path: Path) -> None:
    memory = GoalMemory(tmp_path / "goals" / "justina-router.goal")
    assert memory.load(7) is None
    memory.store(Goal(q=GRASP_POSE))
    memory.store(Goal(q=SECOND_GOAL))
    stored = memory.load(7)
    assert stored is not None and stored.q == SECOND_GOAL
    assert memory.load(6) is None  # another robot's joint count: not this arm's goal
    assert memory.path is not None
    memory.path.write_bytes(b"\xc1")
    assert memory.load(7) is None
    unkept = GoalMemory(None)
    unkept.store(Goal(q=GRASP_POSE))
    assert unkept.load(7) is None
