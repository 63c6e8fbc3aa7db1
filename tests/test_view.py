"""``armscale view``: a Foxglove WebSocket client, speaking the protocol by hand, gets the live stack.

The client is the ``websockets`` library and the Foxglove WebSocket protocol (subprotocol
``foxglove.sdk.v1``: JSON ``serverInfo`` and ``advertise``, a JSON ``subscribe``, binary message
data: opcode 1, uint32 subscription id, uint64 log time, then the CDR payload); payloads are decoded
with mcap-ros2-support's decoder from the schema text the server advertised, not armscale's encoder.
"""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys

import pytest
from mcap_ros2._dynamic import generate_dynamic
from stack_helpers import free_port, stack_config

from armscale.deploy.supervisor import Supervisor

pytest.importorskip("foxglove")
from websockets.sync.client import connect

TOPICS = ("/justina/joint_states", "/justina/mass", "/robot_description", "/tf")


def test_a_foxglove_client_receives_live_joint_states_mass_and_the_urdf():
    port = free_port()
    with Supervisor(stack_config(port, initial_payload_kg=0.25), log_sink=lambda line: None):
        view = subprocess.Popen(
            [sys.executable, "-m", "armscale.deploy.cli", "view", "--connect", f"tcp/127.0.0.1:{port}", "--port",
             str(free_port())], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        try:
            line = view.stdout.readline()
            match = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            assert match, f"no address in {line!r}; stderr: {view.stderr.read() if view.poll() is not None else ''}"
            received = _receive(int(match.group(1)))
        finally:
            view.terminate()
            assert view.wait(timeout=10) == 0
    first, second = received["/justina/joint_states"]
    assert len(first.name) == 7 and len(first.position) == 7 and len(first.effort) == 7
    assert _seconds(second.header.stamp) > _seconds(first.header.stamp)  # live: the gateway's clock moves on
    mass = received["/justina/mass"][0]
    assert mass.status in ("settled", "estimating", "moving", "no_object", "invalid")
    assert mass.header.frame_id == "left_arm_grip_center"
    assert "<robot" in received["/robot_description"][0].data
    assert {t.child_frame_id for t in received["/tf"][0].transforms} >= {"left_arm_link1", "left_arm_grip_center"}


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _receive(ws_port: int) -> dict[str, list]:
    """The first two messages of every topic in TOPICS, decoded."""
    with connect(f"ws://127.0.0.1:{ws_port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
        channels: dict[str, dict] = {}
        while not set(TOPICS) <= set(channels):
            message = ws.recv(timeout=10)
            if isinstance(message, str) and json.loads(message)["op"] == "advertise":
                channels |= {c["topic"]: c for c in json.loads(message)["channels"]}
        subscriptions = {i: channels[topic] for i, topic in enumerate(TOPICS, start=1)}
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channel["id"]} for i, channel in subscriptions.items()]}))
        decoders = {}
        for i, channel in subscriptions.items():
            assert (channel["encoding"], channel["schemaEncoding"]) == ("cdr", "ros2msg")
            decoders[i] = generate_dynamic(channel["schemaName"], channel["schema"])[channel["schemaName"]]
        received: dict[str, list] = {topic: [] for topic in TOPICS}
        while any(len(messages) < 2 for messages in received.values()):
            message = ws.recv(timeout=10)
            if isinstance(message, bytes):
                opcode, subscription, _ = struct.unpack_from("<BIQ", message)
                assert opcode == 1
                messages = received[subscriptions[subscription]["topic"]]
                if len(messages) < 2:
                    messages.append(decoders[subscription](message[13:]))
        return received
