"""``armscale emulate``'s loop: serve the bus until a signal, and, with ``commands``, take orders on a stream.

With a command stream (``armscale emulate --stdin``; how ``armscale demo`` runs its bus, in a process of its
own), one command per line, each answered with one line on ``out``:

* ``mass KG`` puts an object of KG at the profile's grasp point (0 releases it); answered ``mass KG``;
* anything else is answered ``error: <why>`` and changes nothing;
* the end of the stream stops the emulator, as SIGINT does: whoever started it with a pipe and then
  went away (even killed) leaves no bus behind.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import threading
from types import FrameType
from typing import TextIO

from armscale.gateway.emulator.server import DynamixelEmulator

log = logging.getLogger("armscale.emulator")

MAX_MASS_KG = 100.0


def serve_until_signal(emulator: DynamixelEmulator, out: TextIO = sys.stdout, commands: TextIO | None = None) -> int:
    """Start ``emulator``, print ``pty /dev/pts/N`` on ``out`` and serve until SIGINT or SIGTERM, or until
    ``commands`` (if given) ends; meanwhile answer each line of ``commands`` (module docstring)."""
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with emulator:
            _say(out, f"pty {emulator.port_path}")
            if commands is not None:
                # A daemon thread: a blocked readline must not keep a signalled emulator from ending.
                threading.Thread(target=_take_commands, args=(emulator, commands, out, stop),
                                 name="emulator-commands", daemon=True).start()
            while not stop.wait(0.5):
                pass
            log.info("stopping: %d packets received, %d replies sent", emulator.packets_received,
                     emulator.replies_sent)
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    return 0


def _take_commands(emulator: DynamixelEmulator, commands: TextIO, out: TextIO, stop: threading.Event) -> None:
    for line in commands:
        if line.strip():
            _say(out, answer(emulator, line))
    log.info("end of commands: stopping")
    stop.set()


def answer(emulator: DynamixelEmulator, line: str) -> str:
    """Carry out one command line; the line that answers it."""
    words = line.split()
    if words[0] != "mass" or len(words) != 2:
        return f"error: unknown command {line.strip()!r} (the one command is: mass KG)"
    try:
        mass_kg = float(words[1])
    except ValueError:
        return f"error: mass must be a number of kg, got {words[1]!r}"
    if not (math.isfinite(mass_kg) and 0.0 <= mass_kg <= MAX_MASS_KG):
        return f"error: mass must be within 0-{MAX_MASS_KG:g} kg, got {words[1]}"
    emulator.set_payload(mass_kg)
    log.info("payload now %g kg", mass_kg)
    return f"mass {mass_kg!r}"


def _say(out: TextIO, text: str) -> None:
    out.write(text + "\n")
    out.flush()
