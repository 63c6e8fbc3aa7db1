"""The one place a Zenoh configuration is built, from validated settings."""

from __future__ import annotations

import json
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ZenohSettings(BaseModel):
    """How a process joins the Zenoh network.

    The embedded default is a star on loopback: the supervisor runs a Zenoh router listening on
    ``tcp/127.0.0.1:7447`` and every service connects to it as a client, with multicast scouting
    off, so nothing leaves the machine.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["client", "peer", "router"] = Field(default="client", description="Zenoh session mode.")
    connect: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT], description="Endpoints to connect to.")
    listen: list[str] = Field(default_factory=list, description="Endpoints to listen on.")
    multicast_scouting: bool = Field(default=False, description="Zenoh multicast scouting (off: loopback stays put).")
    connect_timeout_s: float = Field(default=5.0, gt=0, le=600, description="How long to wait for connect, s.")

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, endpoints: list[str]) -> list[str]:
        for endpoint in endpoints:
            if "/" not in endpoint:
                raise ValueError(f"endpoint '{endpoint}' must look like tcp/127.0.0.1:7447")
        return endpoints


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.mode))
    config.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    config.insert_json5("connect/endpoints", json.dumps(settings.connect))
    config.insert_json5("listen/endpoints", json.dumps(settings.listen))
    timeout_ms = int(settings.connect_timeout_s * 1000)
    config.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
    return config


class ZenohUnavailableError(RuntimeError):
    """The Zenoh network could not be joined."""


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session, or raise ZenohUnavailableError with what to check."""
    try:
        return zenoh.open(zenoh_config(settings))
    except Exception as e:  # zenoh raises its own ZError for every failure
        where = ", ".join(settings.connect or settings.listen) or "(no endpoint)"
        raise ZenohUnavailableError(
            f"cannot join Zenoh at {where} in {settings.mode} mode: {e} "
            "(is `armscale up` or the zenohd router running, and is the endpoint right?)"
        ) from e
