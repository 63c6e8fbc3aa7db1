"""What recording costs: CPU of the stack with and without ``armscale record``, and MCAP bytes per minute.

The embedded stack (sim gateway in real time, 250 Hz) runs on a free loopback port, holding the object
at the grasp pose after the paper's goal. Phases of ``--seconds`` alternate without and with a recorder
(``--rounds`` times, as the shared machine's load drifts), and each reports:

* services CPU %: CPU seconds of the gateway, estimator, controller and reporter processes over wall
  seconds, in % of one core;
* router CPU %: this process's, where the supervisor runs the Zenoh router (which sends every message
  once more, to the recorder);
* recorder CPU %: the same for the ``armscale record`` process (nothing without it);
* MB/min: the recording's size per minute of recording.

    python bench/record_cost.py [--seconds 30] [--rounds 2] [--output FILE.mcap] [--json]

The machine is shared: compare the two phases of one run, not numbers across runs.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import Column, emit

from armscale.deploy.client import SERVICES, StackClient
from armscale.deploy.config import DeploymentConfig
from armscale.deploy.supervisor import Supervisor
from armscale.shared.profiles import load_profile
from armscale.shared.zenoh_session import open_session

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from stack_helpers import free_port

COLUMNS = [
    Column("round", "round"), Column("phase", "phase"), Column("seconds", "s", ".1f"),
    Column("services_cpu_pct", "services CPU %", ".1f"),
    Column("router_cpu_pct", "router CPU %", ".1f"),
    Column("recorder_cpu_pct", "recorder CPU %", ".1f"), Column("messages", "messages"),
    Column("mb_per_min", "MB/min", ".2f"),
]
TICKS = os.sysconf("SC_CLK_TCK")


def _tree_cpu_s(root: int) -> float:
    """User + system CPU seconds of ``root`` and all its live descendants (from /proc)."""
    parents: dict[int, int] = {}
    times: dict[int, float] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(entry.name)] = int(fields[1])
        times[int(entry.name)] = (int(fields[11]) + int(fields[12])) / TICKS
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        total += times.get(pid, 0.0)
        todo += [child for child, parent in parents.items() if parent == pid]
    return total


def _stack_cpu_s() -> tuple[float, float]:
    """CPU seconds of the services (this process's children) and of this process (supervisor and router)."""
    return sum(_tree_cpu_s(child) for child in _children(os.getpid())), sum(os.times()[:2])


def _percent(before: tuple[float, float], after: tuple[float, float], wall: float) -> dict[str, float]:
    services, router = (100 * (a - b) / wall for a, b in zip(after, before, strict=True))
    return {"services_cpu_pct": services, "router_cpu_pct": router}


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def _without(seconds: float) -> dict[str, object]:
    cpu0, wall0 = _stack_cpu_s(), time.monotonic()
    time.sleep(seconds)
    wall = time.monotonic() - wall0
    return {"phase": "without recorder", "seconds": wall, **_percent(cpu0, _stack_cpu_s(), wall)}


def _with(seconds: float, endpoint: str, path: Path) -> dict[str, object]:
    path.unlink(missing_ok=True)
    recorder = subprocess.Popen(
        [sys.executable, "-m", "armscale.deploy.cli", "record", str(path), "--connect", endpoint, "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    while not path.exists() or path.stat().st_size == 0:
        time.sleep(0.1)
    time.sleep(2.0)  # past its start-up (imports, the session), which a long recording does not see
    cpu0, recorder0, wall0 = _stack_cpu_s(), _tree_cpu_s(recorder.pid), time.monotonic()
    time.sleep(seconds)
    wall = time.monotonic() - wall0
    stack_cpu, recorder_cpu = _percent(cpu0, _stack_cpu_s(), wall), _tree_cpu_s(recorder.pid) - recorder0
    recorder.send_signal(signal.SIGINT)
    out, _ = recorder.communicate(timeout=60)
    if recorder.returncode != 0:
        raise SystemExit(f"armscale record exited {recorder.returncode}")
    stats = json.loads(out.splitlines()[-1])
    return {
        "phase": "with recorder", "seconds": wall, **stack_cpu, "recorder_cpu_pct": 100 * recorder_cpu / wall,
        "messages": sum(stats["messages"].values()), "mb_per_min": path.stat().st_size / 1e6 / stats["duration_s"] * 60,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0, help="length of each phase, s (default 30)")
    parser.add_argument("--rounds", type=int, default=2, help="alternations without / with (default 2)")
    parser.add_argument("--output", type=Path, metavar="FILE.mcap", help="keep the recording here (default: discarded)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = DeploymentConfig.model_validate({
        "zenoh": {"connect": [endpoint]}, "supervisor": {"router_listen": [endpoint]},
        "gateway": {"initial_payload_kg": 0.25},
    })
    rows = []
    with tempfile.TemporaryDirectory() as tmp, Supervisor(config, log_sink=lambda line: None), \
            open_session(config.zenoh) as session:
        client = StackClient(session, config.robot)
        client.wait_for(SERVICES, timeout_s=30.0)
        client.send_goal(load_profile(config.robot).grasp_pose)
        time.sleep(8.0)  # the move and the weighing, so that both phases see the arm holding still
        for round_ in range(1, args.rounds + 1):
            rows.append({"round": round_, **_without(args.seconds)})
            rows.append({"round": round_, **_with(args.seconds, endpoint, args.output or Path(tmp) / "cost.mcap")})
    emit(rows, COLUMNS, args.json, title=f"cost of recording, {args.seconds:.0f} s per phase (2 shared cores)")


if __name__ == "__main__":
    main()
