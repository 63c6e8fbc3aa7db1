"""The whole stack on a busy machine: watchdog entries, late commands and restarts, with and without real time.

What it runs, per row: ``armscale up`` in a process of its own (supervisor, router, the four services, simulated
Justina in real time, holding 0.30 kg, on a free loopback port), for ``--duration`` seconds (60) beside
``--burners`` (2) CPU-bound processes of its own, each a Python busy loop that ends by itself after the run, at
normal priority. Every ``--every`` seconds (3) it also starts an ``armscale goal`` process, alternating between
two poses: starting a client was what pushed the gateway into its watchdog hold on a 2-core machine (#12).

Modes:

* ``normal``: every process on the normal scheduler.
* ``priority``: ``[realtime]`` gives the gateway (80), estimator and controller (70), supervisor (60) and reporter
  (50) SCHED_FIFO.
* ``priority+cpu``: the same, and the gateway, estimator and controller pinned to the last CPU (the supervisor, the
  burners and the clients may run anywhere).

Columns: ``watchdog`` entries into the gateway's watchdog hold while the load runs (counted from ``joint_state``;
the gateway's stop line also counts the one at start-up and the one when the controller stops first), how many of
them came within CLIENT_WINDOW_S of starting an ``armscale goal`` process, ``late`` valid commands that came after
the gateway's wait for them had ended (applied an interval late; the stop line's ``late``), ``stale`` commands
refused as older than 100 ms, ``restarts`` by the supervisor, ``goals`` answered of those sent, ``scheduling`` the
warnings where the mode was not permitted.

The machine is shared: what else runs on it enters every number; compare the rows of one run, and run it more than
once (``--repeat``). Usage: ``python bench/busy_machine.py [--duration 60] [--repeat 2] [--modes normal,priority]
[--json]``.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _common import Column, emit
from stack_helpers import GRASP_POSE, free_port, plain_session, stack_config

from armscale.deploy.client import SERVICES, StackClient
from armscale.shared.realtime import RealtimeConfig

OTHER_POSE = [0.3, 0.2, 0.0, 0.9, 0.0, 0.6, 0.0]
PRIORITIES = {"supervisor": 60, "gateway": 80, "estimator": 70, "controller": 70, "reporter": 50}
"""SCHED_FIFO priorities: the loop above the supervisor (its router), the reporter below it. The reporter is not in
the loop, but the supervisor restarts it when its heartbeat stalls: at normal priority it was restarted twice in a
minute beside the burners."""
RESTART = re.compile(r" supervisor WARNING (\w+) .*; restarting in")
"""A supervisor's restart line: ``<service> killed by ... ; restarting in 0.20 s (restart #1)``."""
CLIENT_WINDOW_S = 3.0
"""A watchdog entry this soon after an ``armscale goal`` process was started is counted as near it, s."""
BURNER = "import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"


def _realtime(mode: str) -> dict[str, RealtimeConfig]:
    if mode == "normal":
        return {}
    cpus = [max(os.sched_getaffinity(0))] if mode == "priority+cpu" else None
    # The supervisor (its router) is left free: pinned with the three it starved behind them, read their beats
    # late and restarted them (5 restarts in 20 s, measured).
    return {name: RealtimeConfig(priority=priority, cpus=None if name == "supervisor" else cpus)
            for name, priority in PRIORITIES.items()}


class _WatchdogCounter:
    """Entries into the watchdog hold, from joint_state (callback: count only, never block)."""

    def __init__(self) -> None:
        self.entries = 0
        self.entered_at: list[float] = []
        self._holding = False
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        message = msgpack.unpackb(sample.payload.to_bytes())
        holding = message["safe_state"] != "active" and message["safe_reason"].startswith("watchdog")
        with self._lock:
            if holding and not self._holding:
                self.entries += 1
                self.entered_at.append(time.monotonic())
            self._holding = holding


CLIENTS = {
    "goal": lambda goal, port: [sys.executable, "-m", "armscale.deploy.cli", "goal", *goal, "--connect",
                                f"tcp/127.0.0.1:{port}", "--timeout", "5"],
    "import": lambda goal, port: [sys.executable, "-c", "import armscale.deploy.cli, armscale.deploy.client, zenoh"],
    "session": lambda goal, port: [sys.executable, "-c", "import time, zenoh, json\nc = zenoh.Config()\n"
                                   "c.insert_json5('mode', '\"client\"')\n"
                                   f"c.insert_json5('connect/endpoints', json.dumps(['tcp/127.0.0.1:{port}']))\n"
                                   "c.insert_json5('scouting/multicast/enabled', 'false')\n"
                                   "s = zenoh.open(c); time.sleep(0.5); s.close()"],
}
"""What is started every ``--every`` seconds: the goal client, or only its imports, or only a Zenoh session."""


def _connect(port: int, up: subprocess.Popen) -> zenoh.Session:
    """A session once the supervisor's router listens (it takes a few seconds on a loaded machine)."""
    deadline = time.monotonic() + 60.0
    while True:
        try:
            return plain_session(port)
        except zenoh.ZError:
            if up.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def one_run(mode: str, duration_s: float, burners: int, every_s: float, client_kind: str = "goal") -> dict[str, object]:
    port = free_port()
    config = stack_config(port, mode="realtime")
    config.realtime = _realtime(mode)
    counter = _WatchdogCounter()
    sent = answered = 0
    launched: list[float] = []
    with tempfile.TemporaryDirectory(prefix="armscale-busy-") as folder:
        deployment = Path(folder) / "deployment.json"
        deployment.write_text(config.model_dump_json())
        log_path = Path(folder) / "up.log"
        # `armscale up` in a process of its own, as a user starts it: the router lives there, not in this process.
        with log_path.open("w") as log:
            up = subprocess.Popen([sys.executable, "-m", "armscale.deploy.cli", "up", "--config", str(deployment)],
                                  stdout=log, stderr=subprocess.STDOUT)
        try:
            with _connect(port, up) as session:
                client = StackClient(session, "justina")
                client.wait_for(SERVICES, timeout_s=60)
                client.send_goal(GRASP_POSE, timeout_s=30)
                client.send_payload(0.3, timeout_s=30)
                time.sleep(3.0)  # on its way and holding the load before the load comes
                subscriber = session.declare_subscriber("armscale/justina/joint_state", counter)
                hogs = [subprocess.Popen([sys.executable, "-c", BURNER.format(seconds=duration_s + 2)])
                        for _ in range(burners)]
                end = time.monotonic() + duration_s
                try:
                    while time.monotonic() < end:
                        goal = [str(q) for q in (OTHER_POSE, GRASP_POSE)[sent % 2]]
                        sent += 1
                        launched.append(time.monotonic())
                        done = subprocess.run(CLIENTS[client_kind](goal, port), capture_output=True)
                        answered += done.returncode == 0
                        time.sleep(max(0.0, min(every_s, end - time.monotonic())))
                finally:
                    for hog in hogs:
                        hog.kill()
                        hog.wait()
                subscriber.undeclare()
        finally:
            up.send_signal(signal.SIGINT)
            up.wait(timeout=30)
        lines = log_path.read_text().splitlines()
    stop_line = next((line for line in lines if "[gateway]" in line and "stopping:" in line), "")
    late = re.search(r"(\d+) late", stop_line)
    safety = {key: int(value) for key, value in re.findall(r"'(\w+)': (\d+)", stop_line)}
    restarted = Counter(match.group(1) for line in lines if (match := RESTART.search(line)))
    scheduling = [line.split("running without: ")[-1] for line in lines if "not permitted here" in line]
    near_client = sum(any(0.0 <= t - start <= CLIENT_WINDOW_S for start in launched) for t in counter.entered_at)
    return {
        "mode": mode, "watchdog": counter.entries, "near_client": near_client,
        "late": int(late.group(1)) if late else None, "stale": safety.get("rejected_stale", 0),
        "restarts": sum(restarted.values()), "restarted": dict(restarted), "goals": f"{answered}/{sent}",
        "duration_s": duration_s, "burners": burners, "scheduling": "; ".join(scheduling) or "as asked",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of load per row (default 60)")
    parser.add_argument("--burners", type=int, default=2, help="CPU-bound processes beside the stack (default 2)")
    parser.add_argument("--every", type=float, default=3.0, help="seconds between armscale goal clients (default 3)")
    parser.add_argument("--client", choices=sorted(CLIENTS), default="goal",
                        help="started every --every s: armscale goal (default), its imports only, a Zenoh session only")
    parser.add_argument("--modes", default="normal,priority", help="comma-separated: normal, priority, priority+cpu")
    parser.add_argument("--repeat", type=int, default=1, help="rounds of all modes (default 1)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = []
    for round_index in range(args.repeat):
        for mode in args.modes.split(","):
            row = one_run(mode, args.duration, args.burners, args.every, args.client)
            row["client"] = args.client
            row["round"] = round_index + 1
            rows.append(row)
            print(f"round {round_index + 1} {mode}: {row}", file=sys.stderr)
    columns = [Column("round", "round"), Column("mode", "mode"), Column("watchdog", "watchdog"),
               Column("near_client", "of them near a client start"), Column("late", "late"), Column("stale", "stale"),
               Column("restarts", "restarts"), Column("goals", "goals"), Column("scheduling", "scheduling")]
    emit(rows, columns, args.json,
         f"{args.duration:g} s beside {args.burners} CPU-bound processes, on {os.cpu_count()} CPUs (shared machine)")


if __name__ == "__main__":
    main()
