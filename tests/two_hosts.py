"""Two computers on one machine: Linux network namespaces joined by a veth pair, a real interface to cut.

``arm`` (10.77.<net>.1) runs the gateway, ``main`` (10.77.<net>.2) the router and the other services, each
with its own ``armscale up``, as ``deploy/two_machines/`` describes. An observer process in ``main``
(tests/two_hosts_observer.py) prints what a subsystem there sees as JSON lines. Needs root and iproute2;
:func:`unavailable` says why not, for a clear skip (under CI=1 a failure: tests/needs.py). The scenarios at
the end measure; tests/test_two_hosts.py holds them to bounds and bench/partition.py prints them.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from stack_helpers import wait_until

PORT = 7447  # each namespace has its own ports: no collision with the host's or another test's
OBSERVER = Path(__file__).with_name("two_hosts_observer.py")


def unavailable() -> str | None:
    """Why namespaces cannot be made here, or None when they can."""
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"asprobe{os.getpid() % 100000}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@dataclass
class Link:
    """The two namespaces and the veth between them."""

    arm_ns: str
    main_ns: str
    arm_if: str
    main_if: str
    arm_address: str
    main_address: str

    @classmethod
    def create(cls, net: int) -> Link:
        tag = f"{os.getpid() % 10000}{net}"
        link = cls(f"as-arm-{tag}", f"as-main-{tag}", f"va{tag}", f"vm{tag}", f"10.77.{net}.1", f"10.77.{net}.2")
        _ip("netns", "add", link.arm_ns)
        _ip("netns", "add", link.main_ns)
        _ip("link", "add", link.arm_if, "type", "veth", "peer", "name", link.main_if)
        for ns, interface, address in ((link.arm_ns, link.arm_if, link.arm_address),
                                       (link.main_ns, link.main_if, link.main_address)):
            _ip("link", "set", interface, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", interface)
            _ip("-n", ns, "link", "set", interface, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        return link

    def cut(self) -> None:
        _ip("-n", self.arm_ns, "link", "set", self.arm_if, "down")

    def restore(self) -> None:
        _ip("-n", self.arm_ns, "link", "set", self.arm_if, "up")

    def destroy(self) -> None:
        for ns in (self.arm_ns, self.main_ns):  # deleting a namespace deletes its end of the veth too
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    @property
    def router(self) -> str:
        return f"tcp/{self.main_address}:{PORT}"


SHIPPED = Path(__file__).resolve().parents[1] / "deploy" / "two_machines"
SHIPPED_ADDRESS = "192.168.1.10"


def deployment(link: Link, side: str, payload_kg: float, bus: str | None = None) -> str:
    """The TOML of one side: the shipped deploy/two_machines/ file, with this link's addresses; on the arm, the
    simulated object to hold, or the Dynamixel gateway on the emulated ``bus``."""
    text = (SHIPPED / f"{side}.toml").read_text().replace(f"{SHIPPED_ADDRESS}:7447", f"{link.main_address}:{PORT}")
    if side != "arm":
        return text
    if bus is None:
        return text + f"\n[gateway]\ninitial_payload_kg = {payload_kg}\n"
    from armscale.gateway.emulator import DEFAULT_MODELS

    joints = ", ".join(f'{{ id = {i + 1}, model = "{m}" }}' for i, m in enumerate(DEFAULT_MODELS["justina"]))
    return text + f'\n[gateway]\nkind = "dynamixel"\n[gateway.dynamixel]\nport = "{bus}"\njoints = [{joints}]\n'


@dataclass
class Lines:
    """A process's output lines as they come, with their arrival times (time.monotonic, shared by namespaces)."""

    process: subprocess.Popen[str]
    lines: list[tuple[float, str]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            with self.lock:
                self.lines.append((time.monotonic(), line.rstrip("\n")))

    def since(self, t0: float, *words: str) -> list[tuple[float, str]]:
        with self.lock:
            return [(t, line) for t, line in self.lines if t >= t0 and all(w in line for w in words)]


def start_up(link: Link, ns: str, config: Path) -> Lines:
    """``armscale up`` in namespace ``ns``; its log lines (services prefixed) are collected."""
    armscale = Path(sys.executable).with_name("armscale")
    process = subprocess.Popen(["ip", "netns", "exec", ns, str(armscale), "up", "--config", str(config)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    return Lines(process)


def stop(lines: Lines, sig: signal.Signals = signal.SIGTERM, timeout_s: float = 10.0) -> None:
    process = lines.process
    if process.poll() is None:
        process.send_signal(sig)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


class Observer:
    """A subsystem on the main computer: reports, heartbeats and joint states as decoded dicts."""

    def __init__(self, link: Link) -> None:
        self.process = subprocess.Popen(
            ["ip", "netns", "exec", link.main_ns, sys.executable, str(OBSERVER), link.router],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True,
        )
        self.events: list[dict] = []
        self.lock = threading.Lock()
        self.ready: queue.Queue[bool] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        if not self.ready.get(timeout=90):
            raise RuntimeError("the observer could not join the main computer's router")

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            event = json.loads(line)
            if event["kind"] == "ready":
                self.ready.put(event["ok"])
                continue
            with self.lock:
                self.events.append(event)
        self.ready.put(False)

    def put_goal(self, q: list[float]) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(json.dumps({"goal": q}) + "\n")
        self.process.stdin.flush()

    def of(self, kind: str, since: float = 0.0, where: Callable[[dict], bool] = lambda e: True) -> list[dict]:
        with self.lock:
            return [e for e in self.events if e["kind"] == kind and e["t"] >= since and where(e)]

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=10)


@dataclass
class TwoHosts:
    link: Link
    folder: Path
    payload_kg: float
    arm: Lines | None = None
    main: Lines | None = None
    observer: Observer | None = None
    bus: Lines | None = None
    """The emulated Dynamixel bus on the arm's computer, when the gateway is a Dynamixel one."""

    def config(self, side: str) -> Path:
        path = self.folder / f"{side}.toml"
        path.write_text(deployment(self.link, side, self.payload_kg, None if self.bus is None else self.bus_path))
        return path

    def start_bus(self) -> None:
        """``armscale emulate dynamixel`` on the arm's computer: the motors, holding the object."""
        armscale = Path(sys.executable).with_name("armscale")
        process = subprocess.Popen(
            ["ip", "netns", "exec", self.link.arm_ns, str(armscale), "emulate", "dynamixel", "--robot", "justina",
             "--mass", str(self.payload_kg), "--held"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        )
        self.bus = Lines(process)
        wait_until(lambda: self.bus is not None and self.bus.since(0.0, "pty /dev/"), 60, "the emulated bus's pty")

    @property
    def bus_path(self) -> str:
        assert self.bus is not None
        return self.bus.since(0.0, "pty /dev/")[0][1].split()[-1]

    def start_main(self) -> None:
        self.main = start_up(self.link, self.link.main_ns, self.config("main"))

    def start_arm(self) -> None:
        self.arm = start_up(self.link, self.link.arm_ns, self.config("arm"))


def two_hosts(folder: Path, net: int, payload_kg: float, gateway: str = "sim") -> Iterator[TwoHosts]:
    """Both sides up and an observer on the main computer; everything torn down afterwards. ``gateway``:
    ``sim``, or ``dynamixel`` on an emulated bus on the arm's computer."""
    link = Link.create(net)
    hosts = TwoHosts(link, folder, payload_kg)
    try:
        if gateway == "dynamixel":
            hosts.start_bus()
        hosts.start_main()
        hosts.observer = Observer(link)
        hosts.start_arm()
        yield hosts
    finally:
        for lines in (hosts.arm, hosts.main, hosts.bus):
            if lines is not None:
                stop(lines)
        if hosts.observer is not None:
            hosts.observer.close()
        link.destroy()


# -- scenarios: each starts from a settled weighing and returns what it measured -------------------------

DRIFT_LINE = re.compile(r"left (\w+) after ([\d.]+) s: moved at most ([\d.]+) rad")


def settled(hosts: TwoHosts, since: float) -> list[dict]:
    assert hosts.observer is not None
    return hosts.observer.of("report", since, lambda r: r["state"] == "settled")


def weigh(hosts: TwoHosts, goal: list[float], timeout_s: float) -> dict:
    """Put ``goal`` once every service beats (the gateway across the link); the first settled report."""
    observer = hosts.observer
    assert observer is not None
    start = time.monotonic()
    for service in ("gateway", "estimator", "controller", "reporter"):
        wait_until(lambda s=service: observer.of("heartbeat", 0.0, lambda b: b["service"] == s), timeout_s,
                   f"the {service}'s heartbeat")
    observer.put_goal(goal)
    at = wait_until(lambda: settled(hosts, 0.0), timeout_s, "a settled report")
    return {"mass_kg": settled(hosts, 0.0)[0]["mass_kg"], "settled_after_s": at - start}


def gateway_pid(hosts: TwoHosts, since: float) -> int:
    """The pid in the gateway's newest heartbeat since ``since``, once one has come."""
    observer = hosts.observer
    assert observer is not None
    wait_until(lambda: observer.of("heartbeat", since, lambda b: b["service"] == "gateway"), 30,
               "a heartbeat of the gateway")
    return observer.of("heartbeat", since, lambda b: b["service"] == "gateway")[-1]["pid"]


def kills(lines: Lines | None, since: float) -> list[str]:
    """Supervisor lines about a stalled, killed or restarted service since ``since``."""
    if lines is None:
        return []
    return [line for word in ("stalled", "SIGKILL", "restarting") for _, line in lines.since(since, word)]


REFERENCE_S = 0.5  # where the arm was: the mean of the joint states seen this long before an outage
SMOOTHING = 10  # consecutive joint states (the observer's every 10th, 0.4 s) averaged against the encoder's noise


def observed_drift(before: list[dict], after: list[dict], back: float) -> float | None:
    """How far the held arm went during an outage, from the joint states the main computer saw: the largest change
    of any joint, rad, from where it was before (``before``, received until the outage) over the states received
    from the outage on (``after``) up to the first one the gateway published following commands again: the first
    active state after a held one, or, when no held state came through, the first active one received after ``back``
    (when the main computer could hear the arm again; states sent before the outage may arrive only then). Positions
    are means of :data:`SMOOTHING` consecutive states, as one reading is off by the encoder's noise (±2 counts,
    3 mrad on Justina). None without states on either side."""
    if not before or not after:
        return None
    reference = [s["q"] for s in before if s["t"] >= before[-1]["t"] - REFERENCE_S]
    q0 = [sum(joint) / len(reference) for joint in zip(*reference, strict=True)]
    first_held = next((i for i, s in enumerate(after) if s.get("safe_state", "active") != "active"), None)
    resumed = next((i for i, s in enumerate(after) if s.get("safe_state", "active") == "active"
                    and (i > first_held if first_held is not None else s["t"] >= back)), None)
    held_through = after if resumed is None else after[:resumed + 1]
    width = min(SMOOTHING, len(held_through))
    drift = 0.0
    for i in range(len(held_through) - width + 1):
        window = [s["q"] for s in held_through[i:i + width]]
        mean = [sum(joint) / width for joint in zip(*window, strict=True)]
        drift = max(drift, *(abs(q - r) for q, r in zip(mean, q0, strict=True)))
    return drift


def worst_drift(hosts: TwoHosts, since: float) -> float | None:
    """The gateway's own account of its safe states since ``since``: the most the arm moved while held, rad."""
    assert hosts.arm is not None
    matches = [DRIFT_LINE.search(line) for _, line in hosts.arm.since(since, "[gateway]", "moved at most")]
    drifts = [float(m.group(3)) for m in matches if m is not None]
    return max(drifts) if drifts else None


def _settled_before(hosts: TwoHosts, start: float, until: float) -> float:
    return [r for r in settled(hosts, start) if r["t"] < until][-1]["mass_kg"]


def link_cut(hosts: TwoHosts, cut_s: float) -> dict:
    """Cut the link for ``cut_s``: what the main side reported meanwhile, and how the weighing came back."""
    observer = hosts.observer
    assert observer is not None
    start = time.monotonic()
    wait_until(lambda: settled(hosts, start), 30, "settled before the cut")
    pid = gateway_pid(hosts, start)
    hosts.link.cut()
    cut_at = time.monotonic()
    mass = _settled_before(hosts, start, cut_at)
    time.sleep(cut_s)
    during = observer.of("report", cut_at + 1.0, lambda r: r["state"] != "settled")
    hosts.link.restore()
    back = time.monotonic()
    again = wait_until(lambda: settled(hosts, back), 30, "settled after the link is back")
    # The gateway's account of its hold comes when the hold ends, which may be after the report settles again (a CI
    # run read the log first and found none): wait for it, the test then bounds what it says.
    wait_until(lambda: worst_drift(hosts, cut_at) is not None, 30, "the gateway's account of its hold")
    # The arm as the main computer saw it: before the cut, and from the cut on (what the gateway published while the
    # link was down comes once it is back, if at all); observed_drift reads them up to the end of the hold.
    before = observer.of("joint_state", 0.0, lambda s: s["t"] < cut_at)
    after = observer.of("joint_state", cut_at, lambda s: s["t"] <= again)
    return {
        "mass_kg": mass, "mass_after_kg": settled(hosts, back)[0]["mass_kg"], "resettled_s": again - back,
        "stale": bool(during) and all(r["stale"] for r in during),
        "kept_kg": during[-1]["last_settled_kg"] if during else None,
        "age_s": during[-1]["settled_age_s"] if during else None,
        "same_gateway": gateway_pid(hosts, back) == pid, "kills": kills(hosts.arm, start) + kills(hosts.main, start),
        "observed_drift_rad": observed_drift(before, after, back),
        "drift_rad": worst_drift(hosts, cut_at),
    }


def main_restart(hosts: TwoHosts) -> dict:
    """SIGKILL the main computer's supervisor (its router and services die with it), start it again."""
    assert hosts.observer is not None and hosts.main is not None
    start = time.monotonic()
    wait_until(lambda: settled(hosts, start), 30, "settled before the kill")
    pid = gateway_pid(hosts, start)
    before = hosts.observer.of("joint_state")  # this observer goes with the main computer
    hosts.observer.close()
    stop(hosts.main, signal.SIGKILL)
    killed_at = time.monotonic()
    mass = _settled_before(hosts, start, killed_at)
    time.sleep(1.0)
    hosts.start_main()
    restarted = time.monotonic()
    hosts.observer = Observer(hosts.link)
    settled_at = wait_until(lambda: settled(hosts, restarted), 60, "settled after the restart")
    resumed = hosts.observer.of("report", restarted, lambda r: r["state"] in ("estimating", "settled"))
    after = hosts.observer.of("joint_state", restarted, lambda s: s["t"] <= settled_at)
    return {
        "mass_kg": mass, "mass_after_kg": settled(hosts, restarted)[0]["mass_kg"],
        "resumed_s": resumed[0]["t"] - restarted, "resettled_s": settled_at - restarted,
        "same_gateway": gateway_pid(hosts, restarted) == pid, "kills": kills(hosts.arm, start),
        "observed_drift_rad": observed_drift(before, after, restarted),
        "drift_rad": worst_drift(hosts, killed_at),
    }


def arm_restart(hosts: TwoHosts, timeout_s: float) -> dict:
    """Stop the arm computer's supervisor and start it again while the main side runs."""
    assert hosts.arm is not None
    start = time.monotonic()
    wait_until(lambda: settled(hosts, start), 30, "settled before the restart")
    stop(hosts.arm)
    hosts.start_arm()
    restarted = time.monotonic()
    observer = hosts.observer
    assert observer is not None
    # The new gateway is a new run (its seq starts over): the estimator weighs afresh, so the report leaves
    # settled first; what counts is the weighing after that.
    left = wait_until(lambda: observer.of("report", restarted, lambda r: r["state"] != "settled"), timeout_s,
                      "the report leaves settled for the new arm")
    settled_at = wait_until(lambda: settled(hosts, left), timeout_s, "settled after the arm side restarted")
    return {"mass_after_kg": settled(hosts, left)[0]["mass_kg"], "resettled_s": settled_at - restarted,
            "kills": kills(hosts.main, start)}
