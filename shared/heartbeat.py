"""Heartbeats: published from each service's main loop, watched by the supervisor and the reporter.

Each beat goes two ways. On Zenoh, for anyone (the reporter, an operator's ``armscale watch``). And,
under a supervisor, down a pipe to it (:class:`LocalBeats`): the supervisor judges its own children by
that pipe alone, a path that never leaves the computer, so a cut network link between a robot's
computers can never make a healthy local service look stalled (the link is reported, not punished).

:meth:`HeartbeatPublisher.beat` must be called from the loop that does the service's work, never
from a thread of its own: a thread would keep beating while the loop is stuck, which is exactly the
failure a heartbeat exists to reveal. So every main loop must also wake at least every
:attr:`HeartbeatPublisher.poll_s`, even when it has no input (the estimator without a gateway).
"""

from __future__ import annotations

import os
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import BinaryIO

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from armscale.shared.keys import Keys
from armscale.shared.schemas.codec import DecodeError, decode, encode
from armscale.shared.schemas.heartbeat import Health, Heartbeat

DETAIL_MAX_CHARS = 200
"""Heartbeat.detail's bound: a longer detail is cut, never a reason for the loop to raise."""


class HeartbeatConfig(BaseModel):
    """How often every service says, from its main loop, that it is still working (docs/interfaces.md)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    period_s: float = Field(
        default=0.1, ge=0.01, le=5, description="Heartbeat period, s; every main loop wakes at least this often."
    )
    stall_periods: int = Field(
        default=3, ge=2, le=100, description="A service silent for this many of its periods is stalled."
    )
    startup_grace_s: float = Field(
        default=20.0, gt=0, le=600,
        description="Time a (re)started service has for its first heartbeat, s.",
    )


SUPERVISOR = "supervisor"
"""The service name a supervisor beats as, on ``heartbeat/supervisor/<host>``."""


class HeartbeatPublisher:
    """Beats on ``armscale/<robot>/heartbeat/<service>`` at most once per ``period_s``.

    :meth:`beat` is meant to be called on every loop iteration: it counts them (the published
    ``loop_rate_hz``) and publishes only when a period has passed, or at once when the health changes.
    Declared on construction; :meth:`close` (or leaving the ``with`` block) beats ``stopping`` and undeclares it.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, service: str, period_s: float,
                 clock: Callable[[], float] = time.monotonic, local: LocalBeats | None = None,
                 watch_router: bool = False) -> None:
        if not period_s > 0:
            raise ValueError(f"heartbeat period must be positive, got {period_s}")
        self.service = service
        self.period_s = period_s
        self._clock = clock
        self._session = session
        self._local = local
        self._watch_router = watch_router
        self._host = socket.gethostname()[:64]
        # One supervisor per computer, so theirs is a key per host: two supervisors of one robot never share one.
        key = keys.supervisor_heartbeat(self._host) if service == SUPERVISOR else keys.heartbeat(service)
        self._publisher = session.declare_publisher(key)
        self._pid = os.getpid()
        self._seq = 0
        self._iterations = 0
        self._last_beat: float | None = None
        self._last_health: Health | None = None

    @property
    def poll_s(self) -> float:
        """The longest the main loop may block between two :meth:`beat` calls, s."""
        return self.period_s / 2

    def beat(self, health: Health = "ok", detail: str = "") -> bool:
        """One loop iteration; True when a heartbeat was published."""
        now = self._clock()
        self._iterations += 1
        last = self._last_beat
        if last is not None and now - last < self.period_s and health == self._last_health:
            return False
        rate = self._iterations / (now - last) if last is not None and now > last else 0.0
        if self._watch_router and health != "stopping" and not self._has_router():
            # Said as what it is: the service itself works, its messages just reach nobody beyond this host.
            health = "degraded" if health == "ok" else health
            detail = "router unreachable" + (f"; {detail}" if detail else "")
        payload = encode(Heartbeat(
            service=self.service, pid=self._pid, seq=self._seq, period_s=self.period_s,
            loop_rate_hz=min(rate, 1e6), health=health, detail=detail[:DETAIL_MAX_CHARS], host=self._host,
        ))
        if self._local is not None:
            self._local.send(payload)
        self._publisher.put(payload)
        self._seq += 1
        self._iterations = 0
        self._last_beat = now
        self._last_health = health
        return True

    def _has_router(self) -> bool:
        """Whether this session reaches a Zenoh router (a client's link, a router's own peers aside)."""
        return bool(list(self._session.info.routers_zid()))

    def close(self) -> None:
        """Say ``stopping`` (so the silence that follows is not taken for a stall), then undeclare."""
        self.beat("stopping")
        self._publisher.undeclare()
        if self._local is not None:
            self._local.close()

    def __enter__(self) -> HeartbeatPublisher:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class LocalBeats:
    """The write end of the pipe a supervisor reads its child's beats from (``ARMSCALE_HEARTBEAT_FD``).

    Frames are a 2-byte little-endian length and the msgpack heartbeat: one ``os.write`` of at most
    PIPE_BUF bytes (4096 on Linux; a beat is a few hundred), so a frame is never split or interleaved.
    The fd is non-blocking: a supervisor too busy to read loses beats, it never stalls the main loop.
    """

    ENV = "ARMSCALE_HEARTBEAT_FD"
    SUPERVISOR_ENV = "ARMSCALE_SUPERVISOR_PID"
    """Beside the fd, the supervisor's pid: a child whose parent is not (or no longer) that pid is an orphan."""

    def __init__(self, fd: int) -> None:
        os.set_blocking(fd, False)
        self._fd: int | None = fd
        self.dropped = 0

    def send(self, payload: bytes) -> None:
        if self._fd is None:
            return
        try:
            os.write(self._fd, struct.pack("<H", len(payload)) + payload)
        except BlockingIOError:
            self.dropped += 1
        except BrokenPipeError:  # the supervisor is gone; deploy.process ends an orphaned service
            self.close()

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_local_beats(stream: BinaryIO, on_beat: Callable[[bytes], None]) -> None:
    """Hand every frame from a :class:`LocalBeats` pipe to ``on_beat`` until the writer closes it."""
    while len(header := stream.read(2)) == 2:
        (size,) = struct.unpack("<H", header)
        payload = stream.read(size)
        if len(payload) < size:
            return
        on_beat(payload)


@dataclass(frozen=True)
class SeenHeartbeat:
    """The newest heartbeat of a service and when it arrived (``clock`` of the tracker), s."""

    heartbeat: Heartbeat
    received_at: float


class HeartbeatTracker:
    """The newest *valid* heartbeat of every service, fed by a Zenoh subscriber callback.

    The callback decodes (a few tens of µs for a message capped at 64 KiB; it neither blocks nor calls
    Zenoh) so that only valid beats are kept: a malformed or misaddressed one is counted and dropped,
    and never displaces the last good beat. Storing raw payloads for later decoding would let one bad
    message, or a flood of them, hide a healthy service's beats and get it killed as stalled.
    """

    def __init__(self, keys: Keys, clock: Callable[[], float] = time.monotonic) -> None:
        self._prefix = keys.key("heartbeat/")
        self._clock = clock
        self._lock = threading.Lock()
        self._seen: dict[str, SeenHeartbeat] = {}
        self.rejected = 0

    @property
    def key_expr(self) -> str:
        """What to subscribe to: every service's heartbeat."""
        return self._prefix + "*"

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.observe(str(sample.key_expr).removeprefix(self._prefix), bytes(sample.payload.to_bytes()))

    def observe(self, service: str, payload: bytes) -> None:
        """One beat that arrived as ``service``'s, from Zenoh or from the service's local pipe."""
        received = self._clock()
        try:
            heartbeat = decode(payload, Heartbeat)
        except DecodeError:
            heartbeat = None
        with self._lock:
            if heartbeat is None or heartbeat.service != service:
                self.rejected += 1
            else:
                self._seen[service] = SeenHeartbeat(heartbeat, received)

    def latest(self, service: str) -> SeenHeartbeat | None:
        """The newest valid heartbeat published as ``service``, or None if none came yet."""
        with self._lock:
            return self._seen.get(service)
