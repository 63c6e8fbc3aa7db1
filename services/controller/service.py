"""The controller process: goals, then quintic trajectories, then PD + gravity, then torque.

Driven by ``estimate/state``: every state estimate gets one ``torque_command`` answering the
sample it was computed from. Until the first goal it holds the pose it first saw.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from services.controller.pd_gravity import PDGravityController
from services.controller.trajectory import QuinticTrajectory
from services.estimator.mass import GraspPoint
from shared.keys import Keys
from shared.schemas.codec import DecodeError, RejectCounter, decode, encode
from shared.schemas.command import TorqueCommand
from shared.schemas.estimate import StateEstimate
from shared.schemas.requests import Goal
from shared.service import EXIT_OK, Inbox, ServiceContext, StopFlag, service_main

SERVICE = "controller"


class ControllerService:
    def __init__(self, context: ServiceContext) -> None:
        self.session = context.session
        self.config = context.config
        self.robot = context.robot
        self.log = context.log
        self.keys = Keys(context.config.robot)
        profile = context.profile
        self.controller = PDGravityController(
            self.robot, np.array(profile.kp), np.array(profile.kd),
            GraspPoint(profile.grasp_frame, np.array(profile.grasp_offset)),
        )
        self.inbox = Inbox(maxsize=64)
        self.rejects = RejectCounter(self.log)
        self.trajectory: QuinticTrajectory | None = None
        self._pending_goal: np.ndarray | None = None

    def run(self, stop: StopFlag) -> int:
        keys = self.keys
        publisher = self.session.declare_publisher(keys.torque_command)
        subscribers = [
            self.session.declare_subscriber(keys.estimate_state, self.inbox.callback(keys.estimate_state)),
            self.session.declare_subscriber(keys.goal, self.inbox.callback(keys.goal)),
        ]
        token = self.session.liveliness().declare_token(keys.alive(SERVICE))
        try:
            while not stop.stopped:
                item = self.inbox.get(timeout_s=0.1)
                if item is None:
                    continue
                key, payload = item
                try:
                    if key == keys.goal:
                        self._accept_goal(decode(payload, Goal, self.robot.n))
                        continue
                    state = decode(payload, StateEstimate, self.robot.n)
                except DecodeError as e:
                    self.rejects.reject(key, e)
                    continue
                publisher.put(encode(self._command(state)))
        finally:
            self.log.info("stopping: %d torque clamps, %d rejected", self.controller.clamp_count, self.rejects.total)
            token.undeclare()
            for subscriber in subscribers:
                subscriber.undeclare()
            publisher.undeclare()
        return EXIT_OK

    def _accept_goal(self, goal: Goal) -> None:
        q = np.array(goal.q)
        outside = (q < self.robot.lower_limit) | (q > self.robot.upper_limit)
        if outside.any():
            self.rejects.reject(self.keys.goal, DecodeError(
                f"goal outside the joint limits at joints {[int(j) + 1 for j in np.nonzero(outside)[0]]}"
            ))
            return
        self._pending_goal = q
        self.log.info("goal %s", np.round(q, 3).tolist())

    def _command(self, state: StateEstimate) -> TorqueCommand:
        q_hat, v_hat = np.array(state.q), np.array(state.v)
        if self._pending_goal is not None or self.trajectory is None:
            start = q_hat if self.trajectory is None else self.trajectory.sample(state.stamp)[0]
            goal = start if self._pending_goal is None else self._pending_goal
            self.trajectory = QuinticTrajectory(start, goal, self.config.controller.mean_speed, t0=state.stamp)
            self._pending_goal = None
        q_d, v_d, _ = self.trajectory.sample(state.stamp)
        command = self.controller.command(q_hat, v_hat, q_d, v_d, state.payload_mass_kg)
        return TorqueCommand(answers_stamp=state.stamp, answers_seq=state.seq, tau=command.tau.tolist())


def main(argv: Sequence[str] | None = None) -> int:
    return service_main(SERVICE, __doc__, ControllerService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
