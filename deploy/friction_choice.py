"""The friction model the estimator assumes where the deployment leaves it to ``auto``: the gateway's servos.

A deployment that forgets ``[estimator.friction]`` must not weigh geared servos as torque sources: on an
emulated MX bus that read 0.30 kg as 0.566, ``settled``. So ``auto`` (the default) takes what the gateway
drives: a Dynamixel gateway's motor models (each checked against the Model Number it answers PING with),
or the sim plant's actuators. Torque sources are ``model = "none"``, written out. The choice and its reason
are logged by every service that uses it (deploy/process.py).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from armscale.gateway.config import GatewayConfig
from armscale.gateway.dynamixel.control_table import MotorModel
from armscale.services.estimator.config import FrictionBoundsConfig
from armscale.shared.servos import ServoError, load_servo

AUTO_MODEL = "m6"
"""The model ``auto`` takes for real servos: BAM's richest (load-dependent, directional, quadratic), the one the
calibration and the weighing gesture are measured with; a servo with no such fit gets its datasheet band."""


@dataclass(frozen=True)
class FrictionChoice:
    """The friction the estimator assumes (its model never ``auto``), and why, in one line for the log."""

    friction: FrictionBoundsConfig
    reason: str


def choose_friction(friction: FrictionBoundsConfig, gateway: GatewayConfig, profile_servos: list[str] | None,
                    motors: list[MotorModel] | None) -> FrictionChoice:
    """``friction`` resolved against the gateway: as written unless ``auto``.

    ``motors``: a Dynamixel gateway's motor model per joint (its configured, PING-checked models), else None.
    Raises ServoError (one line) for a motor with no friction data in armscale.
    """
    if friction.model != "auto":
        why = "torque sources" if friction.model == "none" else "BAM's model"
        return FrictionChoice(friction, f"{why}, as [estimator.friction] model = '{friction.model}' says")
    if gateway.kind == "dynamixel":
        if motors is None:
            raise ServoError("a Dynamixel gateway's friction needs its motor models")
        return _dynamixel_choice(friction, motors)
    actuators = gateway.plant.actuators
    if actuators.set == "ideal":
        return FrictionChoice(friction.model_copy(update={"model": "none"}),
                              "torque sources: the sim gateway's plant has ideal actuators "
                              "([gateway.plant.actuators] set = 'ideal')")
    servos = friction.servos or actuators.servos or profile_servos
    return FrictionChoice(friction.model_copy(update={"model": actuators.set, "servos": servos}),
                          f"BAM's {actuators.set}: the sim gateway's plant has {actuators.set} servos "
                          f"({_counted(servos or [])}); [estimator.friction] model = 'none' ignores their friction")


def _dynamixel_choice(friction: FrictionBoundsConfig, motors: list[MotorModel]) -> FrictionChoice:
    unknown = sorted({m.name for m in motors if m.servo is None})
    if unknown:
        raise ServoError(f"model 'auto': motors {unknown} have no friction data in armscale (name it with "
                         "[gateway.dynamixel.models.<model>] servo); or write [estimator.friction] model yourself, "
                         "'none' for torque sources")
    servos = friction.servos or [m.servo for m in motors if m.servo is not None]
    unidentified = sorted({s for s in servos if not load_servo(s).budget_params(AUTO_MODEL)[1]})
    band = f"; {', '.join(unidentified)}: no BAM fit, a datasheet band (friction_unmodelled)" if unidentified else ""
    drives = _counted([m.name for m in motors])
    return FrictionChoice(friction.model_copy(update={"model": AUTO_MODEL, "servos": servos}),
                          f"BAM's {AUTO_MODEL}: [gateway] kind = 'dynamixel' drives {drives}{band}; "
                          "[estimator.friction] model = 'none' treats them as torque sources")


def _counted(names: list[str]) -> str:
    return ", ".join(f"{count}× {name}" for name, count in Counter(names).items())
