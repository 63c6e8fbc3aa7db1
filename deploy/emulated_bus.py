"""The demo's Dynamixel bus: ``armscale emulate dynamixel --held --stdin`` in a process of its own.

Why a process of its own: a real bus answers whatever the computer driving it is doing. An emulator
inside the demo's process shared the interpreter lock and the garbage collector with the demo's
recorder, whose full collections (85-240 ms, growing with the record; measured in a calibrated
m6 demo) stopped the bus past the motors' 100 ms Bus Watchdog three times in one run, so the arm
dropped to zero torque mid-gesture and the calibration fitted on what was left.

The emulator takes its payload as a command on its stdin (:mod:`~armscale.gateway.emulator.command`);
closing that pipe stops it, so a demo that dies leaves no bus behind.
"""

from __future__ import annotations

import contextlib
import queue
import subprocess
import sys
import threading

START_TIMEOUT_S = 30.0
"""Long enough for a cold start on a loaded machine (Pinocchio's import alone takes ~1 s)."""
ANSWER_TIMEOUT_S = 5.0
STOP_TIMEOUT_S = 5.0


class EmulatedBusError(RuntimeError):
    """The emulator did not start, did not answer, or refused a command; the message says why."""


class EmulatedBus:
    """A context manager: an emulated Dynamixel bus for ``robot`` holding ``mass_kg``, in a child process.

    Args:
        robot: shipped robot profile.
        mass_kg: object in the gripper at start, kg.
        actuators: ``ideal`` or a BAM friction model (``m1`` … ``m6``) on the profile's servos.
        seed: the plant's seed (encoder and current noise, torque constants).
        priority: SCHED_FIFO priority of the bus (hardware never waits for a CPU); None: the normal scheduler.
    """

    def __init__(self, robot: str, mass_kg: float, actuators: str, seed: int, priority: int | None = None) -> None:
        self.command = [sys.executable, "-m", "armscale.deploy.cli", "emulate", "dynamixel", "--robot", robot,
                        "--mass", repr(float(mass_kg)), "--actuators", actuators, "--seed", str(seed),
                        "--held", "--stdin", *([] if priority is None else ["--realtime", str(priority)])]
        self._process: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._lock = threading.Lock()
        self.port_path = ""

    def __enter__(self) -> EmulatedBus:
        # stderr is inherited: the emulator's log lines (the Bus Watchdog's, the payload's) reach the user.
        self._process = subprocess.Popen(self.command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                         bufsize=1)
        threading.Thread(target=self._read, name="emulated-bus-output", daemon=True).start()
        try:
            first = self._answer(START_TIMEOUT_S, "to start")
            if not first.startswith("pty "):
                raise EmulatedBusError(f"the emulator started with {first!r}, not 'pty PATH'")
        except BaseException:
            self._stop()
            raise
        self.port_path = first.removeprefix("pty ")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop()

    def set_payload(self, mass_kg: float) -> None:
        """Put ``mass_kg`` in the gripper (0 releases); EmulatedBusError if the emulator refuses or is gone."""
        with self._lock:
            assert self._process is not None and self._process.stdin is not None
            try:
                self._process.stdin.write(f"mass {float(mass_kg)!r}\n")
                self._process.stdin.flush()
            except OSError as e:
                raise EmulatedBusError(f"the emulator is gone ({e})") from e
            reply = self._answer(ANSWER_TIMEOUT_S, f"to 'mass {mass_kg}'")
        if reply != f"mass {float(mass_kg)!r}":
            raise EmulatedBusError(f"the emulator answered 'mass {mass_kg}' with {reply!r}")

    def _read(self) -> None:
        assert self._process is not None and self._process.stdout is not None
        for line in self._process.stdout:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def _answer(self, timeout_s: float, what: str) -> str:
        try:
            line = self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise EmulatedBusError(f"the emulator did not answer {what} within {timeout_s:g} s") from None
        if line is None:
            assert self._process is not None
            code = self._process.wait()
            raise EmulatedBusError(f"the emulator ended (exit code {code}) before answering {what}")
        return line

    def _stop(self) -> None:
        """End of its stdin first (it stops in order), then SIGTERM, then SIGKILL."""
        process, self._process = self._process, None
        if process is None:
            return
        if process.stdin is not None:
            with contextlib.suppress(OSError):
                process.stdin.close()
        try:
            process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            process.terminate()
            try:
                process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
