"""The sim gateway process: the simulated arm behind Zenoh.

It is the clock: it publishes ``joint_state`` every sample and applies the latest valid
``torque_command``. Until a valid command arrives (and whenever the last one is too old) it holds
the arm itself with gravity compensation of the empty arm plus damping, so that a missing
controller never drops the arm.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from gateway.sim.plant import JointSample, SimulatedArm
from shared.keys import Keys
from shared.payload import Payload
from shared.schemas.codec import DecodeError, RejectCounter, decode, encode
from shared.schemas.command import MAX_COMMAND_AGE_SAMPLES, TorqueCommand
from shared.schemas.joint_state import JointState
from shared.schemas.requests import SimPayload
from shared.service import EXIT_OK, Inbox, ServiceContext, StopFlag, service_main

SERVICE = "gateway"
HOLD_DAMPING = 1.0
"""N·m·s/rad of damping the gateway's own hold adds to gravity compensation."""
VELOCITY_SMOOTHING = 0.1
"""Exponential smoothing of the hold's velocity: ±2 counts of noise differentiated at 250 Hz is ±2.5 rad/s."""


class SimGateway:
    """The plant, its publisher and its command inbox; :meth:`run` is the sampling loop."""

    def __init__(self, context: ServiceContext) -> None:
        session, config, profile, robot, log = (
            context.session, context.config, context.profile, context.robot, context.log
        )
        self.session = session
        self.config = config
        self.profile = profile
        self.robot = robot
        self.log = log
        self.keys = Keys(config.robot)
        gateway = config.gateway
        plant_config = gateway.plant.model_copy(update={
            "position_counts_per_rev": profile.position_counts_per_rev,
            "position_noise_counts": profile.position_noise_counts,
            "torque_bits": profile.torque_bits,
        })
        self.plant = SimulatedArm(robot, profile.default_payload(gateway.initial_payload_kg), plant_config)
        self.inbox = Inbox(maxsize=256)
        self.rejects = RejectCounter(log)
        self.stale_commands = 0
        self.hold_ticks = 0
        self._command: TorqueCommand | None = None
        self._last_q: np.ndarray | None = None
        self._measured_velocity = np.zeros(robot.n)

    def run(self, stop: StopFlag) -> int:
        keys = self.keys
        publisher = self.session.declare_publisher(keys.joint_state)
        subscribers = [
            self.session.declare_subscriber(keys.torque_command, self.inbox.callback(keys.torque_command)),
            self.session.declare_subscriber(keys.sim_payload, self.inbox.callback(keys.sim_payload)),
        ]
        token = self.session.liveliness().declare_token(keys.alive(SERVICE))
        lockstep = self.config.gateway.mode == "lockstep"
        self.log.info("sim %s at %.0f Hz, %s, object %.3f kg", self.profile.name, 1 / self.plant.dt,
                      self.config.gateway.mode, self.plant.payload.mass_kg)
        sample = self.plant.reset(np.array(self.profile.home_pose))
        next_tick = time.monotonic()
        try:
            while not stop.stopped:
                publisher.put(encode(self._joint_state(sample)))
                if lockstep:
                    self._await_answer(sample.seq, stop)
                else:
                    next_tick += self.plant.dt
                    self._drain(until=next_tick, seq=sample.seq)
                self._track_velocity(sample)
                sample = self.plant.step(self._torque(sample))
        finally:
            self.log.info("stopping: arm held on gravity compensation (sim); %d stale commands, %d rejected, "
                          "%d hold ticks", self.stale_commands, self.rejects.total, self.hold_ticks)
            token.undeclare()
            for subscriber in subscribers:
                subscriber.undeclare()
            publisher.undeclare()
        return EXIT_OK

    def _joint_state(self, sample: JointSample) -> JointState:
        return JointState(
            stamp=sample.stamp_s, seq=sample.seq, q=sample.q.tolist(), tau=sample.tau_applied.tolist(),
            safe_state="active" if self._command is not None else "hold",
        )

    def _drain(self, until: float, seq: int) -> None:
        """Handle messages until the wall-clock time ``until``."""
        while (remaining := until - time.monotonic()) > 0:
            item = self.inbox.get(timeout_s=remaining)
            if item is not None:
                self._handle(*item, seq=seq)

    def _await_answer(self, seq: int, stop: StopFlag) -> None:
        deadline = time.monotonic() + self.config.gateway.lockstep_timeout_s
        while not stop.stopped and time.monotonic() < deadline:
            item = self.inbox.get(timeout_s=min(0.05, max(deadline - time.monotonic(), 0.0)))
            if item is not None:
                self._handle(*item, seq=seq)
                if self._command is not None and self._command.answers_seq == seq:
                    return

    def _handle(self, key: str, payload: bytes, seq: int) -> None:
        try:
            if key == self.keys.torque_command:
                command = decode(payload, TorqueCommand, self.robot.n)
                if command.answers_seq > seq:
                    raise DecodeError(f"answers sample {command.answers_seq}, newer than the current {seq}")
                if self._command is None or command.answers_seq >= self._command.answers_seq:
                    self._command = command
            else:
                request = decode(payload, SimPayload)
                offset = self.profile.grasp_offset if request.com_offset is None else tuple(request.com_offset)
                self.plant.set_payload(Payload(mass_kg=request.mass_kg, frame=self.profile.grasp_frame,
                                               com_offset=offset))
                self.log.info("payload now %.3f kg at %s", request.mass_kg, offset)
        except DecodeError as e:
            self.rejects.reject(key, e)

    def _torque(self, sample: JointSample) -> np.ndarray:
        command = self._command
        if command is not None and sample.seq - command.answers_seq <= MAX_COMMAND_AGE_SAMPLES:
            return np.array(command.tau)
        if command is not None:
            self.stale_commands += 1
        self.hold_ticks += 1
        return self.robot.gravity_torque(sample.q) - HOLD_DAMPING * self._measured_velocity

    def _track_velocity(self, sample: JointSample) -> None:
        """A smoothed finite difference of the measured positions, for the hold's damping only."""
        if self._last_q is not None:
            raw = (sample.q - self._last_q) / self.plant.dt
            self._measured_velocity += VELOCITY_SMOOTHING * (raw - self._measured_velocity)
        self._last_q = sample.q


def main(argv: Sequence[str] | None = None) -> int:
    return service_main(SERVICE, __doc__, SimGateway, argv)


if __name__ == "__main__":
    raise SystemExit(main())
