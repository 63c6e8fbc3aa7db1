"""``armscale up``: one Zenoh router plus the services of this machine, kept alive until told to stop.

The supervisor is the only long-lived parent of the services, so it owns three guarantees that no
single service can give on its own:

* start order — the router exists before anything connects to it, and the gateway (which owns the
  arm) comes up before the processes that command it;
* stop order — the controller stops commanding first and the gateway, which makes the arm safe on
  SIGTERM, goes last, then the router; the whole shutdown is bounded (5 s) so a stuck service can
  never keep the machine from stopping;
* no orphans — every child is in its own session (a terminal Ctrl-C reaches only the supervisor, so
  the stop order holds), and every child is reaped, SIGKILLed with its process group if it ignores
  SIGTERM.

A crashed service is restarted after ``restart_backoff_s``; one restarted more than ``storm_restarts``
times within ``storm_window_s`` is in a restart storm: each further restart waits twice as long as the
last, the storm is logged as an error and the supervisor's own heartbeat turns ``degraded``. One that
keeps exiting with code 2 (bad configuration or unreachable Zenoh) is given up on, since restarting
cannot fix its input.

A service that is alive but stuck (SIGSTOP, a wedged loop) is caught by its heartbeat: silent for
``heartbeat.stall_periods`` of its periods (or without a first beat ``startup_grace_s`` after it
started) it is SIGKILLed with its process group and restarted like a crashed one. The supervisor
hears its children's beats down a pipe of each (``shared.heartbeat.LocalBeats``), never through
Zenoh: on a robot split over two computers the router may be on the other one, and a cut link must
cost a pause, not a killed gateway. A lost router is reported (``degraded: router unreachable``, in
every client's heartbeat and in ours), and kills nothing. Silence the supervisor cannot blame on the
service does not count either: while the supervisor itself was not scheduled.

A child dies with its supervisor (``deploy.process``: the parent-death signal is SIGTERM), so a
supervisor started after one was killed never finds an orphan still driving the arm.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import zenoh

from armscale.deploy.config import DeploymentConfig
from armscale.shared.heartbeat import HeartbeatPublisher, HeartbeatTracker, LocalBeats, read_local_beats
from armscale.shared.keys import Keys
from armscale.shared.realtime import children_on_normal
from armscale.shared.service import EXIT_CONFIG, EXIT_OK, RUN_ENV, StopFlag
from armscale.shared.zenoh_security import open_router
from armscale.shared.zenoh_session import ZenohSettings, ZenohUnavailableError, open_session, plain_zenoh_error

#: service -> the Python arguments that run it, followed by ``--config FILE``. Tests may point entries at fakes.
SERVICE_COMMANDS: dict[str, list[str]] = {
    service: ["-m", "armscale.deploy.process", service]
    for service in ("gateway", "estimator", "controller", "reporter", "ros2_bridge")
}

#: The gateway first: it owns the arm and publishes what the others consume; the controller once
#: something is listening to what it commands; the ROS 2 bridge (when enabled) last, as it only relays.
START_ORDER: tuple[str, ...] = ("gateway", "estimator", "reporter", "controller", "ros2_bridge")

#: Stopped phase by phase; services in one phase are stopped together. The controller stops commanding
#: first (and the ROS 2 bridge, which relays goals to it), and the gateway — which makes the arm safe on
#: SIGTERM — is the last one down.
STOP_PHASES: tuple[tuple[str, ...], ...] = (
    ("controller", "ros2_bridge"), ("reporter", "estimator"), ("gateway",),
)

#: Up this long, a service counts as healthy again: an exit with EXIT_CONFIG starts a new count.
STABLE_AFTER_S = 30.0
#: Consecutive exits with EXIT_CONFIG after which a service is no longer restarted.
CONFIG_FAILURES_TO_GIVE_UP = 3
#: Whole-shutdown budget for the children; the router close and joins fit in what is left of 5 s.
STOP_BUDGET_S = 4.0
#: How long to try a router that holds our port before calling the port taken by something else, s.
JOIN_PROBE_S = 1.0
#: After SIGKILL, how long to wait for the kernel to let us reap the child.
KILL_WAIT_S = 0.3
#: How often the monitor looks at the children; bounds restart latency on top of the backoff, and stall
#: detection on top of its 3 heartbeat periods (0.3 s by default: 20 ms keeps it within 7% of that).
POLL_S = 0.02

log = logging.getLogger("supervisor")

LogSink = Callable[[str], object]


class RouterUnavailableError(ZenohUnavailableError):
    """The supervisor's own Zenoh router could not listen (usually: the port is taken)."""


class HeartbeatLinkError(ZenohUnavailableError):
    """Without its own router, the supervisor could not join the external one to watch heartbeats."""


def _stderr_sink(line: str) -> None:
    # Looked up per call, not bound at import: pytest and the CLI may swap sys.stderr.
    sys.stderr.write(line)
    sys.stderr.flush()


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


@dataclass
class _Child:
    """One service slot; the Popen inside it changes at each restart."""

    service: str
    process: subprocess.Popen[str] | None = None
    reader: threading.Thread | None = None
    beats: threading.Thread | None = None
    started_at: float = 0.0
    restart_at: float | None = None
    config_failures: int = 0
    restarts: int = 0
    gave_up: bool = False
    last_exit: int | None = None
    stall: str | None = None
    restart_times: deque[float] = field(default_factory=deque)
    storm: bool = False


class Supervisor:
    """Runs this machine's share of a deployment; see the module docstring for the guarantees.

    ``config_path`` is only where the configuration came from, for the log: the services are always
    handed a JSON copy of the *validated* ``config``, so an in-process caller (``armscale demo``, tests)
    can build a config in code and every service still sees exactly the same one.

    ``log_sink`` receives every service output line, prefixed with ``[<service>] `` and ending in a
    newline; it is called from several reader threads, but never concurrently. Default: stderr.

    ``ready_hint``: what to try next, logged with the "ready" line once every service has beaten.
    """

    def __init__(
        self, config: DeploymentConfig, config_path: Path | None = None, log_sink: LogSink | None = None,
        ready_hint: str = "",
    ) -> None:
        self.config = config
        self._ready_hint = ready_hint
        self._ready = False
        self.config_path = config_path
        self._sink = log_sink or _stderr_sink
        self._sink_lock = threading.Lock()
        listed = set(config.supervisor.services) | ({"ros2_bridge"} if config.ros2.enabled else set())
        self._children: dict[str, _Child] = {name: _Child(name) for name in START_ORDER if name in listed}
        # _lock guards the children table and is held around every poll()+signal pair, so a child is
        # never reaped by one thread while another signals its (possibly reused) pid.
        self._lock = threading.RLock()
        self._stop_lock = threading.Lock()
        self._stopping = threading.Event()
        self._finished = threading.Event()
        self._started = False
        self._stopped = False
        self._router: zenoh.Session | None = None
        self._link: zenoh.Session | None = None
        self._keys = Keys(config.robot)
        self._tracker = HeartbeatTracker(self._keys)
        self._heartbeat: HeartbeatPublisher | None = None
        self._linked = True
        self._awake_since = 0.0
        self._last_check: float | None = None
        self._config_file: Path | None = None
        self._monitor: threading.Thread | None = None
        # A new run id: a controller of this run resumes its goals, never those of an earlier run on a shared router.
        self._env = {**os.environ, "PYTHONUNBUFFERED": "1", RUN_ENV: uuid.uuid4().hex}

    # ----------------------------------------------------------------------------------------------
    # Public API

    def start(self) -> None:
        """Open the router, then start the services in START_ORDER; on any failure nothing is left running."""
        with self._lock:
            if self._started or self._stopping.is_set():
                raise RuntimeError("a Supervisor starts once; make a new one")
            self._started = True
        try:
            self._config_file = self._write_config()
            self._open_router()
            self._open_heartbeat()
            with self._lock:
                for child in self._children.values():
                    if self._stopping.is_set():
                        break
                    self._spawn(child)
            self._monitor = threading.Thread(target=self._monitor_loop, name="supervisor-monitor", daemon=True)
            self._monitor.start()
        except BaseException:
            self.stop()
            raise
        where = self.config_path or "built-in defaults"
        log.info("supervising %s (config: %s)", ", ".join(self._children) or "no services", where)

    def stop(self) -> None:
        """Stop everything in STOP_PHASES order, then the router; idempotent, returns within 5 s."""
        self._stopping.set()  # before taking any lock: no restart may begin from here on
        with self._stop_lock:
            if self._stopped:
                return
            self._stopped = True
            deadline = time.monotonic() + STOP_BUDGET_S
            with self._lock:  # a start that failed early has nothing to report stopping
                ran = self._router is not None or any(c.process is not None for c in self._children.values())
            try:
                if self._monitor is not None and self._monitor is not threading.current_thread():
                    self._monitor.join(timeout=1.0)
                self._stop_children(deadline)
                self._join_readers(deadline + 0.3)
            finally:
                self._close_heartbeats()
                self._close_router()
                self._remove_config_file()
                self._finished.set()
                if ran:
                    log.info("stopped")

    def wait(self, timeout: float | None = None) -> bool:
        """Block until stopped, or until every service has been given up on; False on timeout.

        Giving up on all of them ends the wait because nothing would ever run again: ``armscale up``
        then exits rather than hang with only a router.
        """
        return self._finished.wait(timeout)

    def run_until_signal(self) -> int:
        """Start (if needed), block until SIGINT/SIGTERM, stop; the exit code for ``armscale up``.

        Handlers are installed before starting, so a Ctrl-C during start-up still stops in order
        rather than raising KeyboardInterrupt half-way; the previous handlers are restored after.
        Must run in the main thread (Python delivers signals only there).
        """
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        flag = StopFlag().install()
        try:
            if not self._started:
                self.start()
            while not flag.stopped and not self._finished.is_set():
                flag.event.wait(0.2)
            gave_up_on_all = self._finished.is_set() and not self._stopped
            if flag.stopped:
                log.info("signal received, stopping")
        finally:
            self.stop()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if gave_up_on_all:
            log.error("every service was given up on; exiting")
            return EXIT_CONFIG
        return EXIT_OK

    @property
    def restart_counts(self) -> dict[str, int]:
        """service -> how many times it was restarted (the first start does not count)."""
        with self._lock:
            return {name: child.restarts for name, child in self._children.items()}

    @property
    def last_exit_codes(self) -> dict[str, int | None]:
        """service -> exit code of its latest process that ended (negative: killed by that signal), or None."""
        with self._lock:
            return {name: child.last_exit for name, child in self._children.items()}

    @property
    def in_storm(self) -> frozenset[str]:
        """Services whose restarts are being rate-limited as a restart storm."""
        with self._lock:
            return frozenset(name for name, child in self._children.items() if child.storm)

    @property
    def gave_up(self) -> frozenset[str]:
        """Services no longer restarted because they kept exiting with EXIT_CONFIG."""
        with self._lock:
            return frozenset(name for name, child in self._children.items() if child.gave_up)

    def pids(self) -> dict[str, int | None]:
        """service -> pid of its live process, or None while it is down, waiting for a restart, or given up."""
        with self._lock:
            return {name: child.process.pid if self._alive(child) else None for name, child in self._children.items()}

    def is_running(self, service: str) -> bool:
        """Polls rather than trusting the monitor's last look, so a just-killed child reads as down."""
        with self._lock:
            child = self._children.get(service)
            return child is not None and self._alive(child)

    def __enter__(self) -> Supervisor:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ----------------------------------------------------------------------------------------------
    # Start-up

    def _write_config(self) -> Path:
        """The validated config as JSON (load_config reads .json as JSON); 0600, so only we can read it."""
        fd, name = tempfile.mkstemp(prefix="armscale-", suffix=".json")
        with os.fdopen(fd, "w") as f:
            f.write(self.config.model_dump_json())
        return Path(name)

    def _open_router(self) -> None:
        listen = self.config.supervisor.router_listen
        if not listen:
            log.info("no router_listen: services use an external Zenoh router")
            return
        try:
            self._router = open_router(listen, self.config.supervisor.router_security, self.config.robot)
        except ZenohUnavailableError as e:
            reason = plain_zenoh_error(e.__cause__ or e)
            if self.config.supervisor.router_security is None and self._join_router(listen):
                return
            where = ", ".join(listen)
            raise RouterUnavailableError(
                f"cannot start the Zenoh router on {where}: {reason}, and no Zenoh router answers there (another "
                "program holds the port? change supervisor.router_listen, or `armscale up --connect ENDPOINT` to "
                "join a router elsewhere)"
            ) from e
        hardened = " (mutual TLS, passwords, access control)" if self.config.supervisor.router_security else ""
        log.info("Zenoh router listening on %s%s", ", ".join(listen), hardened)

    def _join_router(self, listen: list[str]) -> bool:
        """Share the Zenoh router that holds our port (a ROS 2 ``rmw_zenohd``, another ``armscale up``), if one does.

        True when one answers and runs no stack of this robot: the services then connect to it as to an external
        router. Two stacks of one robot on one router would be two gateways on one arm, so that is refused.
        A hardened deployment never shares: its router's access control is the point.
        """
        probe = ZenohSettings(mode="client", connect=listen, connect_timeout_s=JOIN_PROBE_S)
        try:
            session = open_session(probe)
        except ZenohUnavailableError:
            return False
        with session:
            routers = [str(zid) for zid in session.info.routers_zid()]
            if not routers:
                return False
            alive = {str(reply.ok.key_expr).rsplit("/", 1)[-1]
                     for reply in session.liveliness().get(self._keys.alive("*"), timeout=1.0) if reply.ok is not None}
        where = ", ".join(listen)
        if alive:
            raise RouterUnavailableError(
                f"the Zenoh router on {where} already serves robot {self.config.robot} ({', '.join(sorted(alive))} "
                "up): stop that stack first, or run this one on a router of its own (supervisor.router_listen and "
                "zenoh.connect on another port)"
            )
        log.info("a Zenoh router already listens on %s (id %s): sharing it", where, routers[0])
        return True

    def _open_heartbeat(self) -> None:
        """Declare our own heartbeat: on our router, or over a link to the external one."""
        session = self._router
        if session is None:
            try:
                session = self._link = open_session(self.config.zenoh.for_service("supervisor"))
            except ZenohUnavailableError as e:
                raise HeartbeatLinkError(
                    f"cannot publish the supervisor's heartbeat: {plain_zenoh_error(e)}"
                ) from e
        self._heartbeat = HeartbeatPublisher(session, self._keys, "supervisor", self.config.heartbeat.period_s,
                                             watch_router=self._link is not None)

    def _close_heartbeats(self) -> None:
        """Undeclare, then close the link (the router is closed after the children are down)."""
        with contextlib.suppress(Exception):  # best effort: the process is going away
            if self._heartbeat is not None:
                self._heartbeat.close()
        self._heartbeat = None
        if self._link is not None:
            link, self._link = self._link, None
            with contextlib.suppress(Exception):
                link.close()

    def _spawn(self, child: _Child) -> None:
        """Start one service; caller holds _lock. Its own session keeps terminal signals away from it."""
        assert self._config_file is not None
        command = SERVICE_COMMANDS[child.service]
        beats_read, beats_write = os.pipe()
        try:
            env = {**self._env, LocalBeats.ENV: str(beats_write), LocalBeats.SUPERVISOR_ENV: str(os.getpid())}
            with children_on_normal():  # each service takes the scheduling of its own [realtime] section
                process = subprocess.Popen(
                    [sys.executable, *command, "--config", str(self._config_file)],
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, errors="replace",
                    start_new_session=True, env=env, pass_fds=(beats_write,),
                )
        except BaseException:
            os.close(beats_read)
            raise
        finally:
            os.close(beats_write)  # the child's copy is the only writer: its exit ends our reader
        child.process = process
        child.beats = threading.Thread(target=self._read_beats, args=(child.service, beats_read),
                                       name=f"supervisor-beats-{child.service}", daemon=True)
        child.beats.start()
        child.started_at = time.monotonic()
        child.restart_at = None
        child.reader = threading.Thread(
            target=self._read_output, args=(child.service, process), name=f"supervisor-{child.service}", daemon=True
        )
        child.reader.start()
        log.info("started %s (pid %d, python %s)", child.service, process.pid, " ".join(command))

    def _read_beats(self, service: str, fd: int) -> None:
        """Feed one child's local heartbeats to the tracker until the child closes its end (or exits)."""
        with os.fdopen(fd, "rb", buffering=0) as stream:
            read_local_beats(stream, lambda payload: self._tracker.observe(service, payload))

    def _read_output(self, service: str, process: subprocess.Popen[str]) -> None:
        """Forward one process's output; keeps draining even if the sink fails, or the child would block."""
        assert process.stdout is not None
        prefix = f"[{service}] "
        with process.stdout as stream:
            for line in stream:
                text = prefix + (line if line.endswith("\n") else line + "\n")
                try:
                    with self._sink_lock:
                        self._sink(text)
                except Exception:  # a broken sink must not wedge the child on a full pipe
                    pass

    # ----------------------------------------------------------------------------------------------
    # Monitoring and restarts

    def _monitor_loop(self) -> None:
        while not self._stopping.wait(POLL_S):
            try:
                self._check_children()
                self._beat()
                self._announce_ready()
            except Exception:  # a bug here must not silently end all restarts
                log.exception("monitor error")

    def _beat(self) -> None:
        if self._heartbeat is None:
            return
        with self._lock:
            storms = [f"{c.service} ({len(c.restart_times)} restarts)" for c in self._children.values() if c.storm]
            given_up = [c.service for c in self._children.values() if c.gave_up]
        problems = ([f"restart storm: {', '.join(storms)}"] if storms else []) + (
            [f"gave up on {', '.join(given_up)}"] if given_up else [])
        self._heartbeat.beat("degraded" if problems else "ok", "; ".join(problems))

    def _announce_ready(self) -> None:
        """Once, when every service has sent its first heartbeat (models built, sessions open, loops running)."""
        if self._ready or not self._children:
            return
        with self._lock:
            pids = {name: child.process.pid for name, child in self._children.items() if child.process is not None}
        beats = {name: self._tracker.latest(name) for name in self._children}
        if len(pids) == len(self._children) and all(
                seen is not None and seen.heartbeat.pid == pids[name] for name, seen in beats.items()):
            self._ready = True
            hint = f"; {self._ready_hint}" if self._ready_hint else ""
            log.info("ready: %s up%s", ", ".join(self._children), hint)

    def _update_link(self, now: float) -> None:
        """Silence is only the services' fault while we were scheduled; the router's loss is only logged."""
        settings = self.config.heartbeat
        if self._last_check is not None and now - self._last_check > settings.stall_periods * settings.period_s / 2:
            self._awake_since = now  # we were not running: what we missed meanwhile proves nothing
        self._last_check = now
        if self._link is None:
            return
        linked = bool(list(self._link.info.routers_zid()))
        if linked and not self._linked:
            log.info("Zenoh router back")
        elif not linked and self._linked:
            log.warning("Zenoh router unreachable: the services here keep running, cut off from the rest")
        self._linked = linked

    def _check_stall(self, child: _Child, now: float) -> None:
        """SIGKILL (with its group) a running child whose heartbeat is overdue; caller holds _lock."""
        assert child.process is not None
        settings = self.config.heartbeat
        grace_from = child.started_at
        seen = self._tracker.latest(child.service)
        if seen is not None and seen.heartbeat.pid == child.process.pid and seen.received_at >= grace_from:
            limit = settings.stall_periods * seen.heartbeat.period_s
            if seen.heartbeat.health == "stopping":  # shutting down in order: it has its stop timeout to exit
                limit = self.config.supervisor.stop_timeout_s
            if now - max(seen.received_at, self._awake_since) <= limit:
                return
            why = f"no heartbeat for {now - seen.received_at:.2f} s (limit {limit:.2f} s)"
        elif now - grace_from <= settings.startup_grace_s:
            return
        else:
            why = f"no heartbeat within {settings.startup_grace_s:.0f} s of its start"
        log.error("%s (pid %d) stalled: %s; SIGKILL", child.service, child.process.pid, why)
        child.stall = why
        self._signal(child, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            child.process.wait(timeout=KILL_WAIT_S)

    def _check_children(self) -> None:
        with self._lock:
            if self._stopping.is_set():
                return
            now = time.monotonic()
            self._update_link(now)
            for child in self._children.values():
                if child.storm and self._storm_over(child, now):
                    log.info("restart storm of %s is over", child.service)
                    child.storm = False
                if child.gave_up:
                    continue
                if child.process is not None and child.restart_at is None:
                    if child.process.poll() is None:
                        self._check_stall(child, now)
                    code = child.process.poll()
                    if code is not None:
                        self._on_exit(child, code, time.monotonic())
                elif child.restart_at is not None and now >= child.restart_at:
                    try:
                        self._spawn(child)
                    except OSError as e:
                        log.error("cannot restart %s: %s", child.service, e)
                        self._schedule_restart(child, now)
                    else:
                        child.restarts += 1
            if self._children and all(child.gave_up for child in self._children.values()):
                self._finished.set()

    def _on_exit(self, child: _Child, code: int, now: float) -> None:
        uptime = now - child.started_at
        child.last_exit = code
        if uptime >= STABLE_AFTER_S:  # it ran fine for a while: this exit is not part of a crash loop
            child.config_failures = 0
        child.config_failures = child.config_failures + 1 if code == EXIT_CONFIG else 0
        what = f"{child.service} {_describe_exit(code)} after {uptime:.1f} s"
        if child.stall is not None:
            what = f"{child.service} stalled ({child.stall}), {_describe_exit(code)} after {uptime:.1f} s"
            child.stall = None
        if child.config_failures >= CONFIG_FAILURES_TO_GIVE_UP:
            child.gave_up = True
            child.restart_at = None
            log.error(
                "%s (bad config or unreachable Zenoh) %d times in a row; not restarting it",
                what, child.config_failures,
            )
            return
        delay = self._schedule_restart(child, now)
        hint = " (bad config or unreachable Zenoh)" if code == EXIT_CONFIG else ""
        log.warning("%s%s; restarting in %.2f s (restart #%d)", what, hint, delay, child.restarts + 1)

    def _storm_over(self, child: _Child, now: float) -> bool:
        """Forget restarts older than the storm window; True when the rest are no storm."""
        settings = self.config.supervisor
        times = child.restart_times
        while times and times[0] < now - settings.storm_window_s:
            times.popleft()
        return len(times) <= settings.storm_restarts

    def _schedule_restart(self, child: _Child, now: float) -> float:
        """The restart delay: the base one, doubling per restart beyond the storm threshold."""
        settings = self.config.supervisor
        self._storm_over(child, now)
        times = child.restart_times
        times.append(now)
        excess = len(times) - settings.storm_restarts
        delay = settings.restart_backoff_s
        if excess > 0:
            delay = min(settings.restart_backoff_s * 2**excess, settings.restart_backoff_max_s)
            if not child.storm:
                log.error("restart storm: %s restarted %d times within %.0f s; restarts rate-limited, now %.1f s "
                          "apart and doubling", child.service, len(times), settings.storm_window_s, delay)
        child.storm = excess > 0
        child.restart_at = now + delay
        return delay

    # ----------------------------------------------------------------------------------------------
    # Shutdown

    def _alive(self, child: _Child) -> bool:
        """Caller holds _lock; polling reaps, which is why it happens only under the lock."""
        return child.process is not None and child.process.poll() is None

    def _signal(self, child: _Child, sig: signal.Signals) -> None:
        """SIGTERM goes to the service alone (it cleans up its own helpers); SIGKILL to its whole group.

        Under _lock and only while the child is unreaped, so its pid — and process group id — cannot
        have been reused by an unrelated process.
        """
        with self._lock:
            if not self._alive(child):
                return
            assert child.process is not None
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if sig == signal.SIGKILL:
                    os.killpg(child.process.pid, sig)
                else:
                    child.process.send_signal(sig)

    def _wait_all(self, children: list[_Child], until: float) -> list[_Child]:
        """Poll until all have exited or ``until``; the ones still alive."""
        while True:
            with self._lock:
                alive = [child for child in children if self._alive(child)]
            if not alive or time.monotonic() >= until:
                return alive
            time.sleep(0.02)

    def _stop_children(self, deadline: float) -> None:
        grace_max = self.config.supervisor.stop_timeout_s
        for index, phase in enumerate(STOP_PHASES):
            with self._lock:
                children = [self._children[name] for name in phase if name in self._children]
                running = [child for child in children if self._alive(child)]
            if not running:
                continue
            # Share what is left of the budget with the phases still to come, so a stuck controller
            # cannot eat the gateway's chance to make the arm safe.
            phases_left = len(STOP_PHASES) - index
            share = (deadline - time.monotonic()) / phases_left - KILL_WAIT_S
            grace = max(0.0, min(grace_max, share))
            for child in running:
                self._signal(child, signal.SIGTERM)
            stubborn = self._wait_all(running, time.monotonic() + grace)
            for child in stubborn:
                log.warning("%s did not stop within %.1f s of SIGTERM; SIGKILL", child.service, grace)
                self._signal(child, signal.SIGKILL)
            self._wait_all(stubborn, time.monotonic() + KILL_WAIT_S)
            for child in running:
                assert child.process is not None
                code = child.process.returncode
                if code is None:
                    log.error("%s (pid %d) could not be reaped", child.service, child.process.pid)
                else:
                    log.info("%s %s", child.service, _describe_exit(code))

    def _join_readers(self, until: float) -> None:
        with self._lock:
            readers = [thread for child in self._children.values() for thread in (child.reader, child.beats)
                       if thread is not None]
        for reader in readers:
            if reader is not threading.current_thread():
                reader.join(timeout=max(0.0, until - time.monotonic()))

    def _close_router(self) -> None:
        if self._router is None:
            return
        router, self._router = self._router, None
        try:
            router.close()
        except Exception as e:  # closing is best effort: the process is going away
            log.warning("closing the Zenoh router: %s", plain_zenoh_error(e))

    def _remove_config_file(self) -> None:
        if self._config_file is not None:
            with contextlib.suppress(OSError):
                self._config_file.unlink()
            self._config_file = None
