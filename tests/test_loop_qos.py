"""The control loop's QoS: from the deployment file to the publishers the services declare."""

from __future__ import annotations

import pytest
import zenoh
from pydantic import ValidationError

from armscale.deploy.config import DeploymentConfig
from armscale.shared.loop_qos import LoopQos


def test_the_loop_keys_are_put_express_at_real_time_priority_dropping_by_default():
    assert DeploymentConfig().zenoh.loop.publisher_options() == {
        "express": True, "priority": zenoh.Priority.REAL_TIME, "congestion_control": zenoh.CongestionControl.DROP}


def test_a_deployment_sets_the_loop_qos_and_a_bad_value_is_refused():
    config = DeploymentConfig.model_validate({"zenoh": {"loop": {"express": False, "priority": "data",
                                                                 "congestion_control": "block"}}})
    assert config.zenoh.loop.publisher_options() == {
        "express": False, "priority": zenoh.Priority.DATA, "congestion_control": zenoh.CongestionControl.BLOCK}
    assert config.zenoh.for_service("gateway").loop == config.zenoh.loop
    for bad in ({"priority": "urgent"}, {"congestion_control": "wait"}, {"expres": True}):
        with pytest.raises(ValidationError):
            LoopQos.model_validate(bad)
