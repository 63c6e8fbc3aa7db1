"""The two-computer deployment across a real interface: weigh over the link, cut it, kill a side.

Two network namespaces joined by a veth pair (tests/two_hosts.py): the arm's computer runs the sim
gateway holding 0.30 kg, the main computer the router and the other services. The bounds are the
issue's (#17); bench/partition.py prints the measured numbers.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import two_hosts as th
from needs import require

from armscale.shared.profiles import load_profile

PAYLOAD_KG = 0.30
GOAL = load_profile("justina").grasp_pose
STARTUP_S = 90.0  # both sides' imports and models on a loaded 2-core machine, and the move to the goal
RESETTLE_S = 3.0  # the report is settled again this long after the link is back
RESUME_S = 5.0  # after the main computer's supervisor restarts, once its new services are up
HOLD_RAD = 0.01  # how far the held arm may move while nobody commands it
SAME_MASS = 0.02

_why_not = th.unavailable()


@pytest.fixture(scope="module", autouse=True)
def _namespaces() -> None:
    """Before the module's other fixtures: without namespaces there are no two hosts to make."""
    require(_why_not is None, f"network namespaces (root and iproute2): {_why_not}")


@pytest.fixture(scope="module")
def hosts(tmp_path_factory) -> Iterator[th.TwoHosts]:
    yield from th.two_hosts(tmp_path_factory.mktemp("two_hosts"), net=7, payload_kg=PAYLOAD_KG)


@pytest.fixture(scope="module")
def weighed(hosts: th.TwoHosts) -> dict:
    return th.weigh(hosts, GOAL, STARTUP_S)


def _same(mass: float, reference: float) -> bool:
    return abs(mass - reference) / reference < SAME_MASS


def test_weighs_across_the_link(weighed: dict) -> None:
    assert _same(weighed["mass_kg"], PAYLOAD_KG)


@pytest.mark.parametrize("cut_s", [2.0, 10.0])
def test_a_link_cut_costs_a_pause_never_the_arm(hosts: th.TwoHosts, weighed: dict, cut_s: float) -> None:
    cut = th.link_cut(hosts, cut_s)
    assert cut["kills"] == [] and cut["same_gateway"]
    # While the arm is unreachable the report keeps the last settled value, flagged stale, with its age.
    assert cut["stale"] and cut["kept_kg"] == pytest.approx(cut["mass_kg"], rel=0.005)
    assert cut["age_s"] >= cut_s - 1.5
    # The arm stays put: measured here, from the joint states the main computer received over the link; the
    # gateway's own log line about its hold ("moved at most ... rad") only seconds that.
    assert cut["observed_drift_rad"] is not None and cut["observed_drift_rad"] < HOLD_RAD
    assert cut["drift_rad"] is not None and cut["drift_rad"] < HOLD_RAD
    assert cut["resettled_s"] < RESETTLE_S and _same(cut["mass_after_kg"], cut["mass_kg"])


def test_main_computer_supervisor_killed_and_restarted(hosts: th.TwoHosts, weighed: dict) -> None:
    restart = th.main_restart(hosts)
    assert restart["kills"] == [] and restart["same_gateway"]
    assert restart["observed_drift_rad"] is not None and restart["observed_drift_rad"] < HOLD_RAD
    assert restart["drift_rad"] is not None and restart["drift_rad"] < HOLD_RAD
    # A new estimator weighs afresh; the time includes its start-up (imports, the model) on a loaded machine.
    assert restart["resumed_s"] < RESUME_S + 5.0
    assert _same(restart["mass_after_kg"], restart["mass_kg"])


def test_arm_computer_supervisor_restarted_while_main_runs(hosts: th.TwoHosts, weighed: dict) -> None:
    # A restarted sim gateway is a new arm at home holding the configured object: the controller takes it
    # back to the last goal, and the weighing starts over.
    restart = th.arm_restart(hosts, STARTUP_S)
    assert restart["kills"] == []
    assert _same(restart["mass_after_kg"], PAYLOAD_KG)
