"""The emulated bus as `armscale demo` runs it: `armscale emulate dynamixel --stdin`, in a process of its own."""

from __future__ import annotations

import os

import pytest

from armscale.deploy.emulated_bus import EmulatedBus, EmulatedBusError
from armscale.gateway.emulator import DynamixelEmulator
from armscale.gateway.emulator.command import answer


def test_a_mass_command_sets_the_payload_and_a_bad_one_changes_nothing():
    emulator = DynamixelEmulator("justina", mass_kg=0.1)
    assert answer(emulator, "mass 0.3\n") == "mass 0.3"
    assert emulator.plant.payload.mass_kg == 0.3
    for line, why in [("mass x", "a number of kg"), ("mass -1", "within 0-100 kg"), ("mass nan", "within 0-100 kg"),
                      ("grasp 0.3", "unknown command"), ("mass 1 2", "unknown command")]:
        reply = answer(emulator, line)
        assert reply.startswith("error: ") and why in reply, reply
    assert emulator.plant.payload.mass_kg == 0.3


def test_the_bus_process_answers_and_ends_with_its_stdin():
    with EmulatedBus("justina", 0.0, "m6", seed=3) as bus:
        assert os.path.exists(bus.port_path)
        bus.set_payload(0.25)
        with pytest.raises(EmulatedBusError, match="within 0-100 kg"):
            bus.set_payload(101.0)
        bus.set_payload(0.0)  # still answering after a refusal
        process = bus._process
        assert process is not None and process.poll() is None
    assert process.wait(timeout=1) == 0, "the end of its stdin stops it in order, not a signal"
    assert not os.path.exists(bus.port_path)


def test_a_bus_that_cannot_start_says_why():
    with pytest.raises(EmulatedBusError, match=r"ended \(exit code 2\)"), EmulatedBus("no-such-robot", 0.0, "ideal", 0):
        pass
