"""The whole stack on a busy machine: watchdog entries, late commands and restarts, with and without real time.

What it runs, per row: the stack as ``armscale up`` runs it (supervisor, router, the four services, simulated
Justina in real time, holding 0.30 kg, on a free loopback port), for ``--duration`` seconds (60) beside
``--burners`` (2) CPU-bound processes of its own, each a Python busy loop that ends by itself after the run, at
normal priority. Every ``--every`` seconds (3) it also starts an ``armscale goal`` process, alternating between
two poses: starting a client was what pushed the gateway into its watchdog hold on a 2-core machine (#12).

Modes:

* ``normal``: every process on the normal scheduler.
* ``priority``: ``[realtime]`` gives the supervisor (60), gateway (80), estimator and controller (70) SCHED_FIFO.
* ``priority+cpu``: the same, and those four pinned to the last CPU (the burners and clients may run anywhere).

Columns: ``watchdog`` entries into the gateway's watchdog hold (counted from ``joint_state``, and in the
gateway's stop line), ``late`` valid commands that came after the gateway's wait for them had ended (applied an
interval late; the stop line's ``late``), ``stale`` commands refused as older than 100 ms, ``restarts`` by the
supervisor, ``goals`` answered of those sent, ``scheduling`` the warnings where the mode was not permitted.

The machine is shared: what else runs on it enters every number; compare the rows of one run, and run it more than
once (``--repeat``). Usage: ``python bench/busy_machine.py [--duration 60] [--repeat 2] [--modes normal,priority]
[--json]``.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _common import Column, emit
from stack_helpers import GRASP_POSE, free_port, plain_session, stack_config

from armscale.deploy.client import SERVICES, StackClient
from armscale.deploy.supervisor import Supervisor
from armscale.shared.realtime import RealtimeConfig, apply_realtime

OTHER_POSE = [0.3, 0.2, 0.0, 0.9, 0.0, 0.6, 0.0]
PRIORITIES = {"supervisor": 60, "gateway": 80, "estimator": 70, "controller": 70}
BURNER = "import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"


def _realtime(mode: str) -> dict[str, RealtimeConfig]:
    if mode == "normal":
        return {}
    cpus = [max(os.sched_getaffinity(0))] if mode == "priority+cpu" else None
    return {name: RealtimeConfig(priority=priority, cpus=cpus) for name, priority in PRIORITIES.items()}


class _WatchdogCounter:
    """Entries into the watchdog hold, from joint_state (callback: count only, never block)."""

    def __init__(self) -> None:
        self.entries = 0
        self._holding = False
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        message = msgpack.unpackb(sample.payload.to_bytes())
        holding = message["safe_state"] != "active" and message["safe_reason"].startswith("watchdog")
        with self._lock:
            self.entries += holding and not self._holding
            self._holding = holding


def one_run(mode: str, duration_s: float, burners: int, every_s: float) -> dict[str, object]:
    port = free_port()
    config = stack_config(port, mode="realtime")
    config.realtime = _realtime(mode)
    # The supervisor runs in this process; what [realtime.supervisor] gives `armscale up`, it gets here.
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0)
    warnings = apply_realtime(config.realtime.get("supervisor"), logging.getLogger("bench"))
    lines: list[str] = []
    counter = _WatchdogCounter()
    sent = answered = 0
    try:
        with Supervisor(config, log_sink=lines.append) as supervisor, plain_session(port) as session:
            client = StackClient(session, "justina")
            client.wait_for(SERVICES, timeout_s=30)
            client.send_goal(GRASP_POSE)
            client.send_payload(0.3)
            time.sleep(3.0)  # on its way and holding the load before the load comes
            subscriber = session.declare_subscriber("armscale/justina/joint_state", counter)
            hogs = [subprocess.Popen([sys.executable, "-c", BURNER.format(seconds=duration_s + 2)])
                    for _ in range(burners)]
            end = time.monotonic() + duration_s
            pose = 0
            try:
                while time.monotonic() < end:
                    goal = [str(q) for q in (OTHER_POSE, GRASP_POSE)[pose % 2]]
                    pose += 1
                    sent += 1
                    done = subprocess.run([sys.executable, "-m", "armscale.deploy.cli", "goal", *goal, "--connect",
                                           f"tcp/127.0.0.1:{port}", "--timeout", "5"], capture_output=True)
                    answered += done.returncode == 0
                    time.sleep(max(0.0, min(every_s, end - time.monotonic())))
            finally:
                for hog in hogs:
                    hog.kill()
                    hog.wait()
            subscriber.undeclare()
            restarts = {name: n for name, n in supervisor.restart_counts.items() if n}
    finally:
        os.sched_setaffinity(0, before[2])
        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
    stop_line = next((line for line in lines if "[gateway]" in line and "stopping:" in line), "")
    late = re.search(r"(\d+) late", stop_line)
    safety = {key: int(value) for key, value in re.findall(r"'(\w+)': (\d+)", stop_line)}
    scheduling = [line.split("running without: ")[-1] for line in lines if "not permitted here" in line]
    return {
        "mode": mode, "watchdog": counter.entries, "watchdog_stop_line": safety.get("safe_watchdog", 0),
        "late": int(late.group(1)) if late else None, "stale": safety.get("rejected_stale", 0),
        "restarts": sum(restarts.values()), "restarted": restarts, "goals": f"{answered}/{sent}",
        "duration_s": duration_s, "burners": burners,
        "scheduling": "; ".join(warnings + scheduling) or "as asked",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of load per row (default 60)")
    parser.add_argument("--burners", type=int, default=2, help="CPU-bound processes beside the stack (default 2)")
    parser.add_argument("--every", type=float, default=3.0, help="seconds between armscale goal clients (default 3)")
    parser.add_argument("--modes", default="normal,priority", help="comma-separated: normal, priority, priority+cpu")
    parser.add_argument("--repeat", type=int, default=1, help="rounds of all modes (default 1)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = []
    for round_index in range(args.repeat):
        for mode in args.modes.split(","):
            row = one_run(mode, args.duration, args.burners, args.every)
            row["round"] = round_index + 1
            rows.append(row)
            print(f"round {round_index + 1} {mode}: {row}", file=sys.stderr)
    columns = [Column("round", "round"), Column("mode", "mode"), Column("watchdog", "watchdog"),
               Column("watchdog_stop_line", "(stop line)"), Column("late", "late"), Column("stale", "stale"),
               Column("restarts", "restarts"), Column("goals", "goals"), Column("scheduling", "scheduling")]
    emit(rows, columns, args.json,
         f"{args.duration:g} s beside {args.burners} CPU-bound processes, on {os.cpu_count()} CPUs (shared machine)")


if __name__ == "__main__":
    main()
