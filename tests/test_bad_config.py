"""Bad configuration, at every entry point: exit code 2 and one line naming the field, before Zenoh or
the hardware is touched.

Every deployment file here also points Zenoh at a port nobody listens on and the Dynamixel gateway at
a serial port that does not exist: an entry point that went past validation would fail on one of
those instead, with a message that names neither field, so each test proves the order too.
"""

from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import pytest
from stack_helpers import free_port

from armscale.shared.profiles import load_profile

MISSING_PORT = "/nonexistent/armscale-ttyUSB"
_JUSTINA = load_profile("justina")


@dataclass(frozen=True)
class ConfigCase:
    """One bad deployment file: its parts, and what the one error line must contain."""

    expected: str
    top: str = ""
    dynamixel: str = ""
    tables: str = ""

    def text(self, zenoh_port: int) -> str:
        # A Dynamixel arm throughout, so that the gateway would open MISSING_PORT if it got that far.
        return (f"{self.top}"
                f'[zenoh]\nconnect = ["tcp/127.0.0.1:{zenoh_port}"]\nconnect_timeout_s = 0.5\n'
                f'[supervisor]\nrouter_listen = ["tcp/127.0.0.1:{zenoh_port}"]\n'
                f'[gateway]\nkind = "dynamixel"\n[gateway.dynamixel]\nport = "{MISSING_PORT}"\n{self.dynamixel}'
                f"{self.tables}")


CONFIG_CASES: dict[str, ConfigCase] = {
    "wrong_type": ConfigCase("controller.mean_speed: Input should be a valid number",
                             tables='[controller]\nmean_speed = "fast"\n'),
    "unknown_key": ConfigCase("reporter.publish_rate: Extra inputs are not permitted",
                              tables="[reporter]\npublish_rate = 10\n"),
    "unknown_robot": ConfigCase("robot: unknown robot 'nosuchrobot' (shipped robots:", top='robot = "nosuchrobot"\n'),
    "realtime_priority": ConfigCase("realtime.gateway.priority: Input should be less than or equal to 98",
                                    tables="[realtime.gateway]\npriority = 99\n"),
    "motors_not_the_arm": ConfigCase(f"gateway.dynamixel: 1 joints configured, the arm has {len(_JUSTINA.grasp_pose)}",
                                     dynamixel='joints = [{ id = 1, model = "XM430-W350" }]\n'),
    "friction_model_not_published": ConfigCase("estimator.friction: servo 'mx64' has no m1 parameters",
                                               tables='[estimator.friction]\nmodel = "m1"\n'),
}

SERVICES = ("gateway", "estimator", "controller", "reporter")
CONFIG_ENTRY_POINTS: dict[str, list[str]] = {
    **{service: ["-m", "armscale.deploy.process", service, "--config"] for service in SERVICES},
    "armscale up": ["-m", "armscale.deploy.cli", "up", "--config"],
    "armscale gateway dynamixel": ["-m", "armscale.deploy.cli", "gateway", "dynamixel", "--port", MISSING_PORT,
                                   "--config"],
}
FULL_MATRIX = ("estimator", "gateway", "armscale up")
"""Entry points run with every case; the others share their code path (deploy.process, or the CLI's
own loading) and run one case of each kind: a field load_config rejects, and one only the robot can."""
SPOT_CASES = ("wrong_type", "motors_not_the_arm")
CONFIG_MATRIX = [(entry, case) for entry in CONFIG_ENTRY_POINTS for case in CONFIG_CASES
                 if entry in FULL_MATRIX or case in SPOT_CASES]

_URDF = str(_JUSTINA.urdf_path)
SIMULATE_CASES: dict[str, tuple[list[str], str]] = {
    "missing_urdf": (["--urdf", "missing.urdf", "--base", "a", "--tip", "b"], "--urdf: URDF not found: missing.urdf"),
    "tip_not_in_model": (["--urdf", _URDF, "--base", _JUSTINA.base_frame, "--tip", "nosuchframe"],
                         "--tip: frame 'nosuchframe' is not in the URDF (frames: ["),
    "base_not_in_model": (["--urdf", _URDF, "--base", "nosuchframe", "--tip", _JUSTINA.tip_frame],
                          "--base: frame 'nosuchframe' is not in the URDF"),
    "unknown_robot": (["--robot", "nosuchrobot"], "--robot: unknown robot 'nosuchrobot'"),
}


@dataclass(frozen=True)
class Outcome:
    code: int
    stderr: str


def _run(args: list[str]) -> Outcome:
    proc = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120)
    return Outcome(proc.returncode, proc.stderr)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory) -> dict[tuple[str, str], Outcome]:
    """The whole matrix, four processes at a time (each spends ~1 s importing)."""
    folder = tmp_path_factory.mktemp("bad_config")
    zenoh_port = free_port()
    runs: dict[tuple[str, str], list[str]] = {}
    for case, config in CONFIG_CASES.items():
        path = folder / f"{case}.toml"
        path.write_text(config.text(zenoh_port))
    for entry, case in CONFIG_MATRIX:
        runs[(entry, case)] = [*CONFIG_ENTRY_POINTS[entry], str(folder / f"{case}.toml")]
    for case, (options, _) in SIMULATE_CASES.items():
        runs[("armscale simulate", case)] = ["-m", "armscale.deploy.cli", "simulate", *options, "--duration", "1"]
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = dict(zip(runs, pool.map(_run, runs.values()), strict=True))
    for (entry, case), outcome in sorted(results.items()):  # the matrix, for the record (pytest -s)
        print(f"{entry:28} {case:19} exit {outcome.code}  {outcome.stderr.strip()[:150]}")
    return results


def _one_line(outcome: Outcome) -> str:
    lines = outcome.stderr.splitlines()
    assert len(lines) == 1, outcome.stderr
    return lines[0]


@pytest.mark.parametrize(("entry", "case"), CONFIG_MATRIX, ids=[f"{e}-{c}" for e, c in CONFIG_MATRIX])
def test_bad_deployment_file_exits_2_with_one_line_naming_the_field(outcomes, entry, case):
    outcome = outcomes[(entry, case)]
    line = _one_line(outcome)
    assert outcome.code == 2, outcome.stderr
    assert CONFIG_CASES[case].expected in line
    # A service logs it at ERROR; the armscale command writes it as `armscale <command>: ...`.
    assert " ERROR bad configuration: " in line or line.startswith("armscale ")
    # Neither Zenoh nor the serial port was tried: their errors would have come instead.
    assert "cannot join Zenoh" not in line and "cannot open" not in line


@pytest.mark.parametrize("case", SIMULATE_CASES)
def test_bad_simulate_option_exits_2_with_one_line_naming_the_option(outcomes, case):
    outcome = outcomes[("armscale simulate", case)]
    line = _one_line(outcome)
    assert outcome.code == 2
    assert line.startswith("armscale simulate: " + SIMULATE_CASES[case][1])

