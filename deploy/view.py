"""``armscale view``: a running stack, live, in Foxglove (optional extra ``armscale[view]``: foxglove-sdk).

A Foxglove WebSocket server on 127.0.0.1 streams the ROS 2 channels of :mod:`armscale.deploy.mirror`
(the very bytes ``armscale record`` writes), ``/robot_description`` (the URDF, repeated every
DESCRIPTION_PERIOD_S since the protocol keeps nothing for a late subscriber) and ``/tf`` for the 3D panel.
Open Foxglove, "Open connection", ``ws://127.0.0.1:PORT``.

Zenoh callbacks only queue the bytes; one thread turns them into ROS 2 messages and hands them to the
server, which sends only what a client subscribed to.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import signal
import sys
import threading
import time

import foxglove
import zenoh

from armscale.deploy.mirror import MirrorChannel, Ros2Mirror
from armscale.shared import ros2_messages as ros2
from armscale.shared.keys import Keys
from armscale.shared.profiles import load_profile, load_robot
from armscale.shared.zenoh_session import ZenohSettings, open_session

DESCRIPTION_PERIOD_S = 1.0
"""How often the URDF is sent again, s: a panel opened later draws the arm within this."""

log = logging.getLogger("armscale.view")


class FoxgloveView:
    """Serves one robot's mirror channels on ``ws://127.0.0.1:port`` (0: a free port, see :attr:`port`)."""

    def __init__(self, robot: str, port: int) -> None:
        profile = load_profile(robot)
        self.mirror = Ros2Mirror(profile, load_robot(profile))
        self.keys = Keys(profile.name)
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=f"armscale {profile.name}", host="127.0.0.1", port=port,
                                                context=self.context)
        except Exception as e:  # the SDK raises its own error types, a port in use among them
            raise OSError(str(e)) from e
        self.port = self.server.port
        self.channels = {
            channel.topic: foxglove.Channel(
                channel.topic, message_encoding="cdr", context=self.context,
                schema=foxglove.Schema(name=channel.typename, encoding="ros2msg",
                                       data=ros2.msgdef(channel.typename).encode()),
            )
            for channel in self.mirror.channels
        }
        self._queue: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._pump, name="foxglove-view", daemon=True)
        self._thread.start()

    def on_sample(self, sample: zenoh.Sample) -> None:
        self._queue.put((str(sample.key_expr), bytes(sample.payload.to_bytes())))

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()
        self.server.stop()

    def _pump(self) -> None:
        prefix = self.keys.prefix + "/"
        description_due = 0.0
        while True:
            now = time.monotonic()
            if now >= description_due:
                self._log(self.mirror.description, self.mirror.robot_description())
                description_due = now + DESCRIPTION_PERIOD_S
            try:
                item = self._queue.get(timeout=max(description_due - now, 0.0))
            except queue.Empty:
                continue
            if item is None:
                return
            key, payload = item
            for channel, data in self.mirror.translate(key.removeprefix(prefix), payload):
                self._log(channel, data)

    def _log(self, channel: MirrorChannel, data: bytes) -> None:
        self.channels[channel.topic].log(data, log_time=time.time_ns())


def serve_until_signal(settings: ZenohSettings, robot: str, port: int) -> int:
    """``armscale view``: serve until SIGINT/SIGTERM."""
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    with open_session(settings) as session, contextlib.ExitStack() as declared:
        view = FoxgloveView(robot, port)
        declared.callback(view.close)
        declared.enter_context(session.declare_subscriber(view.keys.key("**"), view.on_sample))
        sys.stdout.write(f"Foxglove: open ws://127.0.0.1:{view.port} (armscale/{robot}/**; Ctrl-C stops)\n")
        sys.stdout.flush()
        stop.wait()
    return 0
