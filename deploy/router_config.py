"""``armscale router-config``: the router ``armscale up`` would run, as a Zenoh JSON5 file for ``zenohd -c FILE``.

The file holds what differs from Zenoh's defaults in the very configuration the supervisor opens
(``shared.zenoh_security.router_settings``), so the two cannot drift apart: with a hardened deployment, its TLS
files, password dictionary, deny-by-default access control and size caps. Give the deployment an empty
``supervisor.router_listen`` (or run ``armscale up --connect ENDPOINT``) to use that external router instead.
"""

from __future__ import annotations

import json

import zenoh

from armscale.deploy.config import DeploymentConfig
from armscale.shared.zenoh_security import router_settings
from armscale.shared.zenoh_session import DEFAULT_ENDPOINT, zenoh_config


def _differences(ours: object, default: object) -> object | None:
    """The parts of ``ours`` that are not ``default``'s; None when there are none."""
    if isinstance(ours, dict) and isinstance(default, dict):
        kept = {}
        for key, value in ours.items():
            if key not in default:
                kept[key] = value
            elif (differs := _differences(value, default[key])) is not None:
                kept[key] = differs
        return kept or None
    return None if ours == default else ours


def router_config_json5(config: DeploymentConfig) -> str:
    """The deployment's router; ``supervisor.router_listen`` empty: the default loopback endpoint."""
    listen = config.supervisor.router_listen or [DEFAULT_ENDPOINT]
    ours = json.loads(str(zenoh_config(*router_settings(listen, config.supervisor.router_security, config.robot))))
    entries = _differences(ours, json.loads(str(zenoh.Config()))) or {}
    hardened = "hardened (mutual TLS, passwords, access control, size caps)" if config.supervisor.router_security \
        else "open to every client that reaches it"
    header = (f"// The Zenoh router of armscale robot '{config.robot}', {hardened}.\n"
              "// Run it with `zenohd -c FILE` from the directory `armscale up` runs in (file paths are relative).\n")
    return header + json.dumps(entries, indent=2) + "\n"
