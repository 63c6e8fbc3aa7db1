"""The ``armscale`` command.

Exit codes: 0 success, 2 bad input (one line on stderr naming the problem, never a traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from armscale.deploy import calibrate_command, recording_commands, tare_command, weigh_command
from armscale.deploy.config import DeploymentConfig
from armscale.services.estimator.core import METHODS
from armscale.shared.profiles import DEFAULT_ROBOT, ProfileError, load_profile, shipped_robots
from armscale.shared.robot_model import RobotModelError
from armscale.shared.service import LOG_LEVEL_ENV
from armscale.shared.servos import FRICTION_MODELS
from armscale.shared.zenoh_session import DEFAULT_ENDPOINT

EXIT_REJECTED = 1
"""The stack answered a request with no: a goal it rejected."""
EXIT_BAD_INPUT = 2
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
CLIENT_CONNECT_S = 1.0
"""How long a client command tries to reach the router before it says none is there, s."""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("armscale")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


class UsageError(Exception):
    """Bad input from the command line; the message is shown as is."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="armscale", description="Feel the mass in a robot's gripper.")
    parser.add_argument("--version", action="version", version=f"armscale {_version()}")
    parser.add_argument("--log-level", choices=LOG_LEVELS, type=str.upper, default=None,
                        help="log level of this command and of the services it starts (default INFO)")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sim = commands.add_parser(
        "simulate",
        help="run the paper's experiment in one process (lock-step, no network)",
        description="The arm starts at rest at home holding the object, moves to the grasp pose on a quintic "
        "and holds it, while the estimator weighs the object.",
    )
    arm = sim.add_argument_group("arm")
    arm.add_argument("--robot", default=DEFAULT_ROBOT, help=f"shipped robot ({', '.join(shipped_robots())})")
    arm.add_argument("--urdf", type=Path, help="an arm with no shipped profile: its URDF (needs --base, --tip)")
    arm.add_argument("--base", help="base frame of the chain (with --urdf)")
    arm.add_argument("--tip", help="tip frame of the chain, where the object is held (with --urdf)")
    for end in ("base", "tip"):
        arm.add_argument(f"--{end}-type", choices=["body", "joint", "fixed"],
                         help=f"which frame --{end} means where a link and a joint share the name (default: the link)")
    run = sim.add_argument_group("experiment")
    run.add_argument("--mass", type=float, default=0.25, help="object mass, kg (default 0.25)")
    run.add_argument("--com-offset", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="object CoM in the grasp frame, m (default: the profile's grasp point)")
    run.add_argument("--goal", type=float, nargs="+", metavar="Q", help="goal pose, rad (default: the grasp pose)")
    run.add_argument("--duration", type=float,
                     help="simulated seconds (default 20; with the weighing gesture, until 4 s after its end)")
    run.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    run.add_argument("--noise-counts", type=int, help="encoder noise, ±counts (default: the profile's)")
    run.add_argument("--param-error", type=float, default=0.0, metavar="FRAC",
                     help="scale the estimator's link masses and inertias by 1+FRAC (the paper's ±0.2 study)")
    run.add_argument("--method", choices=METHODS, default="lsq", help="estimation method (default lsq)")
    run.add_argument("--controller", choices=["tracking", "paper"],
                     help="tracking: the reference's dynamics fed forward, gains from the model; paper: PD + gravity "
                          "with the profile's gains, the paper's experiment (default: tracking; paper with "
                          "--method paper or geared servos)")
    run.add_argument("--grasp-at", type=float, metavar="S", help="start empty; the object appears at S seconds")
    run.add_argument("--release-at", type=float, metavar="S", help="the object vanishes at S seconds")
    run.add_argument("--tare", action="store_true",
                     help="tare first: the same run with an empty gripper, whose residual is then subtracted")
    servo = sim.add_argument_group("servos")
    servo.add_argument("--actuators", choices=["ideal", *FRICTION_MODELS], default="ideal",
                       help="ideal torque sources (default), or every joint's servo under BAM's friction model "
                            "m1..m6 (the profile names the servos), rotor inertia, torque constants off by up to "
                            "±10%% and Present Current's resolution and noise")
    servo.add_argument("--friction-scale", type=float, default=1.0, metavar="S",
                       help="every friction term of the servos times S (default 1; needs --actuators m1..m6)")
    _add_mismatch_options(servo)
    servo.add_argument("--friction-bounds", choices=["none", *FRICTION_MODELS], metavar="MODEL",
                       help="the friction model the estimator bounds the mass with (default: --actuators' model, "
                            "none for ideal); 'none' shows an estimator that ignores the friction")
    servo.add_argument("--believed-mass", type=float, default=0.0, metavar="KG",
                       help="the mass the controller compensates until the estimator is confident of one "
                            "(default 0): a stale belief the estimate must not hand back")
    weigh = sim.add_argument_group("weighing gesture (needs a friction model: --actuators m1..m6 or --friction-bounds)")
    weigh.add_argument("--gesture", action="store_true",
                       help="once at rest at the goal, sweep the distal joints one way and back at a steady speed, "
                            "and weigh on those sweeps (the friction's sign known)")
    weigh.add_argument("--gesture-joints", type=int, nargs="+", metavar="J",
                       help="joints to sweep, 0-based (default: the two most distal the object loads)")
    weigh.add_argument("--gesture-speed", type=float, metavar="RAD_S", help="sweep speed, rad/s (default 0.2)")
    weigh.add_argument("--calibrate", action="store_true",
                       help="calibrate the servos first (two gestures with the gripper empty, then two holding "
                            "--reference-kg), then run with the gesture, weighing with that calibration")
    weigh.add_argument("--reference-kg", type=float, default=0.25, metavar="KG",
                       help="the calibration's reference mass, kg (default 0.25)")
    weigh.add_argument("--calibration-file", type=Path, metavar="FILE",
                       help="weigh with the calibration in FILE; with --calibrate, store the new one there")
    out = sim.add_argument_group("output")
    out.add_argument("--json", action="store_true", help="print the summary as JSON on the last line")
    out.add_argument("--plot", type=Path, metavar="FILE.png", help="write the paper's figures to a PNG")
    up = commands.add_parser(
        "up",
        help="run this machine's services and a Zenoh router until Ctrl-C",
        description="Start a Zenoh router and the services of the deployment, restart those that crash, "
        "and on SIGINT/SIGTERM stop them in order (controller first, gateway last).",
    )
    up.add_argument("--config", type=Path, metavar="FILE",
                    help="deployment TOML (default: the simulated arm on loopback)")
    up.add_argument("--connect", metavar="ENDPOINT",
                    help="run no router: join the Zenoh router at ENDPOINT (a ROS 2 rmw_zenohd, another machine's)")
    demo = commands.add_parser(
        "demo",
        help="start the whole stack in processes and weigh the object the way another subsystem would",
        description="Starts gateway (sim), estimator, reporter and controller through the supervisor, puts the "
        "paper's grasp goal, watches the arm and the estimate, queries `mass`, compares it with the true mass, "
        "writes a plot and stops the stack.",
    )
    demo.add_argument("--robot", default=None, help="shipped robot (default: the deployment's, justina)")
    demo.add_argument("--mass", type=float, default=0.25, help="object mass, kg (default 0.25)")
    demo.add_argument("--config", type=Path, metavar="FILE", help="deployment TOML (default: embedded)")
    demo.add_argument("--gateway", choices=["sim", "dynamixel"], default="sim",
                      help="sim, or the Dynamixel gateway on an emulated bus backed by the simulator")
    demo.add_argument("--actuators", choices=["ideal", *FRICTION_MODELS], default="ideal",
                      help="the arm's servos: ideal torque sources (default) or BAM's friction model on the profile's "
                           "servos, for the plant behind either gateway; the estimator bounds the mass with it")
    demo.add_argument("--plot", type=Path, default=Path("armscale_demo.png"), metavar="FILE.png",
                      help="where to write the plot (default armscale_demo.png)")
    demo.add_argument("--tare-file", type=Path, metavar="FILE",
                      help="weigh with the tare stored in FILE (default: no tare, whatever the deployment names)")
    demo.add_argument("--record", type=Path, metavar="FILE.mcap",
                      help="record every key of the run to an MCAP file; with --calibrate, the calibration taken is "
                           "kept beside it (FILE.calibration.json, replaced) and attached, for armscale replay")
    demo.add_argument("--calibrate", type=float, metavar="KG",
                      help="once at rest, calibrate the servos with a KG reference mass (armscale calibrate; the demo "
                      "sets it on either gateway), then weigh --mass with the gesture (needs --actuators m1..m6)")
    demo.add_argument("--json", action="store_true", help="print the summary as JSON on the last line")
    recording_commands.add_parsers(commands, _client_options)
    router = commands.add_parser(
        "router-config", help="print the deployment's Zenoh router as a zenohd JSON5 config",
        description="Print the router `armscale up` runs (hardened config included) as JSON5 for `zenohd -c FILE`, "
        "so that an external router can replace the built-in one (then empty supervisor.router_listen).",
    )
    router.add_argument("--config", type=Path, metavar="FILE", help="deployment TOML (default: embedded)")
    router.add_argument("--robot", default=None, help="robot key segment (default: the deployment's, justina)")
    gateway = commands.add_parser(
        "gateway", help="run a gateway process on its own (the supervisor normally starts it)",
        description="Run the Dynamixel gateway: PING and check the motors, current mode, Bus Watchdog, torque on "
        "with gravity hold, then the 250 Hz cycle, publishing joint_state and applying torque_command.",
    )
    gateway.add_argument("kind", choices=["dynamixel"], help="gateway kind")
    gateway.add_argument("--port", required=True, metavar="DEV", help="serial device, e.g. /dev/ttyUSB0")
    gateway.add_argument("--baud", type=int, default=None, help="bus baud rate (default 1000000)")
    gateway.add_argument("--ids", default=None, metavar="1,2,...", help="motor ids in chain order (default 1..n)")
    gateway.add_argument("--robot", default=None, help="shipped robot (default: the deployment's, justina)")
    gateway.add_argument("--config", type=Path, metavar="FILE", help="deployment TOML (Zenoh, motor models, ...)")
    for name, text in (("mass", "query the running stack's mass report once"),
                       ("watch", "print the running stack's mass reports as they come, until Ctrl-C")):
        client = commands.add_parser(name, help=text, description=text)
        client.add_argument("--json", action="store_true", help="print each report as JSON (docs/interfaces.md)")
        _client_options(client)
    for name, module, summary, description in (
        ("tare", tare_command, "weigh the empty gripper: record the arm's residual and subtract it from now on",
         "Queries armscale/<robot>/tare: the estimator records the empty arm while it is still, fits "
         "what its model gets wrong, stores it in the deployment's [estimator_service] tare_file (if it names one) "
         "and applies it near the poses it was taken at. Exit 1 when refused (an object held)."),
        ("calibrate", calibrate_command,
         "calibrate the servos: a weighing gesture empty, one holding --reference-kg, and a fit",
         "Asks the controller for the weighing gesture twice (gripper empty, then holding the reference "
         "mass: set by the command on the sim gateway, by you on a real arm) and armscale/<robot>/calibrate to keep "
         "each as a pass, then to fit each swept joint's torque constant and friction scale, store them in the "
         "deployment's [estimator_service] calibration_file (if it names one) and apply them. Exit 1 when refused."),
        ("weigh", weigh_command,
         "make the weighing gesture now and print the mass it weighed (servos with friction)",
         "Asks the controller for the weighing gesture (armscale/<robot>/gesture; asked again while the "
         "arm still moves to a goal), waits for it to end and for the mass report after it to settle, and prints "
         "it. Exit 1 when the gesture is refused or the report does not settle (it says why)."),
    ):
        command = commands.add_parser(name, help=summary, description=description)
        module.add_arguments(command)
        _client_options(command)
    goal = commands.add_parser(
        "goal", help="move the arm of the running stack to a pose",
        description="Query armscale/<robot>/goal: the controller accepts the goal and moves there on a quintic "
        "trajectory, or rejects it and says why (exit 1). Asked again until the controller answers.",
    )
    goal.add_argument("q", type=float, nargs="+", metavar="Q", help="goal joint positions, rad")
    goal.add_argument("--timeout", type=float, default=10.0, metavar="S",
                      help="how long to wait for the controller's answer, s (default 10)")
    goal.add_argument("--json", action="store_true", help="print the controller's answer as JSON")
    _client_options(goal)
    payload = commands.add_parser(
        "payload", help="sim only: attach (grasp) or, with 0, release an object",
        description="Query sim/payload: the sim gateway of the running stack attaches the object and says so, or "
        "rejects it and says why (exit 1). Asked again until it answers (exit 2 if it does not within --timeout).",
    )
    payload.add_argument("mass", type=float, metavar="KG", help="object mass, kg (0 releases)")
    payload.add_argument("--com-offset", type=float, nargs=3, metavar=("X", "Y", "Z"),
                         help="object CoM in the grasp frame, m (default: the robot's grasp point)")
    payload.add_argument("--timeout", type=float, default=5.0, metavar="S",
                         help="how long to wait for the sim gateway, s (default 5)")
    _client_options(payload)
    emulate = commands.add_parser(
        "emulate", help="emulate a motor bus on a pty, backed by the simulated arm, until Ctrl-C",
        description="Open a pty that behaves as the arm's motor bus (one Dynamixel per joint, Protocol 2.0) and "
        "print `pty /dev/pts/N`: open that path where the USB adapter's port would go.",
    )
    emulate.add_argument("kind", choices=["dynamixel"], help="bus to emulate")
    emulate.add_argument("--robot", default=DEFAULT_ROBOT, help=f"shipped robot ({', '.join(shipped_robots())})")
    emulate.add_argument("--mass", type=float, default=0.0, help="object in the gripper, kg (default 0)")
    emulate.add_argument("--baud", type=int, default=1_000_000, help="Baud Rate register's rate (default 1000000)")
    emulate.add_argument("--return-delay-us", type=float, default=0.0, metavar="US",
                         help="Return Delay Time, µs (default 0; the factory value is 500)")
    emulate.add_argument("--seed", type=int, default=0, help="encoder noise and fault seed (default 0)")
    emulate.add_argument("--model", default=None, metavar="NAME",
                         help="every motor of this model (default: the robot's own; e.g. XM430-W350)")
    emulate.add_argument("--wire-time", action="store_true",
                         help="answer at the pace of a real bus at --baud (10 bits a byte), not at once")
    emulate.add_argument("--held", action="store_true",
                         help="the arm is held still (on a stand, by hand) until a motor's torque first comes on; "
                         "without it, an arm not at a rest pose falls from power-on")
    emulate.add_argument("--actuators", choices=["ideal", *FRICTION_MODELS], default="ideal",
                         help="ideal torque sources (default), or the profile's servos under BAM's model m1..m6, "
                              "as with simulate")
    emulate.add_argument("--friction-scale", type=float, default=1.0, metavar="S",
                         help="every friction term of the servos times S (default 1; needs --actuators m1..m6)")
    _add_mismatch_options(emulate)
    emulate.add_argument("--faults", default="", metavar="SPEC",
                         help="fault injection, comma-separated NAME[:VALUE][@ID[+ID...]]: crc[:P], truncated[:P], "
                         "wrong_id[:P] (probability, default 1), late[:T] (5ms, 0.2s; default 100ms), silence, "
                         "overload; @ids aims a fault at those motors. Example: crc:0.1,late:50ms@3")
    emulate.add_argument("--realtime", type=int, default=None, metavar="PRIORITY",
                         help="run the bus under SCHED_FIFO at PRIORITY (1-98), as hardware that never waits for a "
                         "CPU (needs CAP_SYS_NICE; one warning without)")
    emulate.add_argument("--stdin", action="store_true",
                         help="take commands on stdin, one a line, each answered on stdout: `mass KG` puts KG in "
                         "the gripper (0 releases it); the end of stdin stops the emulator")
    return parser


def _client_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default=None, help="robot key segment (default: the deployment's, justina)")
    parser.add_argument("--config", type=Path, metavar="FILE", help="deployment TOML whose Zenoh settings to use")
    parser.add_argument("--connect", metavar="ENDPOINT", help="Zenoh endpoint (default tcp/127.0.0.1:7447)")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.log_level is not None:
        os.environ[LOG_LEVEL_ENV] = args.log_level  # the services the supervisor starts inherit it
    commands = {"simulate": _simulate, "up": _up, "demo": _demo, "emulate": _emulate, "gateway": _gateway,
                "router-config": _router_config, **recording_commands.HANDLERS}
    try:
        return commands.get(args.command, _client_command)(args)
    except UsageError as e:
        sys.stderr.write(f"armscale {args.command}: {e}\n")
        return EXIT_BAD_INPUT


def _add_mismatch_options(group: argparse._ActionsContainer) -> None:
    """A plant that is not the estimator's (#25): servos and links off what the estimator assumes, seeded."""
    group.add_argument("--friction-scale-range", type=float, nargs=2, metavar=("LO", "HI"),
                       help="each joint's friction times its own factor drawn in [LO, HI] (seeded; needs --actuators "
                            "m1..m6)")
    group.add_argument("--friction-param-spread", type=float, default=0.0, metavar="FRAC",
                       help="each BAM parameter of each joint times 1 + U(-FRAC, FRAC) (seeded; default 0; needs "
                            "--actuators m1..m6)")
    group.add_argument("--torque-constant-spread", type=float, metavar="FRAC",
                       help="true torque constants drawn in 1 ± FRAC of the datasheet's (seeded; default 0.1; needs "
                            "--actuators m1..m6)")
    group.add_argument("--link-mass-spread", type=float, default=0.0, metavar="FRAC",
                       help="each link's true mass and rotational inertia times 1 + U(-FRAC, FRAC) (seeded; "
                            "default 0); the estimator keeps the URDF's")


def _mismatch(args: argparse.Namespace) -> dict[str, object]:
    """The actuators' mismatch options as ActuatorConfig fields; UsageError where ideal actuators have no servos."""
    servo_options = {"--friction-scale-range": args.friction_scale_range is not None,
                     "--friction-param-spread": args.friction_param_spread != 0.0,
                     "--torque-constant-spread": args.torque_constant_spread is not None}
    given = [name for name, on in servo_options.items() if on]
    if args.actuators == "ideal" and given:
        raise UsageError(f"{given[0]} needs --actuators m1..m6 (ideal actuators have no servos to differ)")
    actuators: dict[str, object] = {"friction_param_spread": args.friction_param_spread}
    if args.friction_scale_range is not None:
        actuators["friction_scale_range"] = tuple(args.friction_scale_range)
    if args.torque_constant_spread is not None:
        actuators["torque_constant_spread"] = args.torque_constant_spread
    return actuators


def _simulate(args: argparse.Namespace) -> int:
    from armscale.deploy.simulate import SimulationConfig, WeighingError, prepare, run

    if args.urdf is not None and (args.base is None or args.tip is None):
        raise UsageError("--urdf needs --base FRAME and --tip FRAME")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UsageError(f"--plot must name a .png file, got {args.plot}")
    if args.actuators == "ideal" and args.friction_scale != 1.0:
        raise UsageError("--friction-scale needs --actuators m1..m6 (ideal actuators have no servo friction)")
    mismatch = _mismatch(args)
    try:
        config = SimulationConfig(
            robot=args.robot,
            urdf=args.urdf,
            base_frame=args.base,
            tip_frame=args.tip,
            base_frame_type=args.base_type,
            tip_frame_type=args.tip_type,
            controller=args.controller,
            mass_kg=0.0 if args.grasp_at is not None else args.mass,
            com_offset=tuple(args.com_offset) if args.com_offset else None,
            goal=args.goal,
            duration_s=args.duration,
            seed=args.seed,
            noise_counts=args.noise_counts,
            param_error=args.param_error,
            tare=args.tare,
            payload_changes=_payload_changes(args),
            estimator={"method": args.method, "friction": {"model": _friction_bounds(args)}},
            believed_mass_kg=args.believed_mass,
            plant={"actuators": {"set": args.actuators, "friction_scale": args.friction_scale, **mismatch},
                   "link_mass_spread": args.link_mass_spread},
            gesture=_gesture(args),
            calibrate=args.calibrate,
            reference_kg=args.reference_kg,
            calibration_file=args.calibration_file,
        )
        prepare(config)
    except ValidationError as e:
        raise UsageError(_describe(e)) from e
    except (ProfileError, RobotModelError) as e:
        raise UsageError(f"{_option_at_fault(args, e)}: {e}") from e
    except ValueError as e:
        raise UsageError(str(e)) from e
    from armscale.deploy.progress import Progress

    try:
        with Progress() as progress:
            result = run(config, progress)
    except WeighingError as e:
        raise UsageError(str(e)) from e
    if args.plot is not None:
        from armscale.deploy.plot import plot_result

        try:
            plot_result(result, args.plot)
        except OSError as e:
            raise UsageError(f"cannot write {args.plot}: {e.strerror or e}") from e
    sys.stdout.write(_human_summary(result.summary) + "\n" + (f"  plot            {args.plot}\n" if args.plot else ""))
    if args.json:
        sys.stdout.write(json.dumps(result.summary) + "\n")
    return 0


def _gesture(args: argparse.Namespace) -> dict[str, object]:
    gesture: dict[str, object] = {"enabled": args.gesture or args.calibrate or args.calibration_file is not None}
    if args.gesture_joints is not None:
        gesture["joints"] = args.gesture_joints
    if args.gesture_speed is not None:
        gesture["speed_rad_s"] = args.gesture_speed
    return gesture


def _friction_bounds(args: argparse.Namespace) -> str:
    if args.friction_bounds is not None:
        return str(args.friction_bounds)
    return "none" if args.actuators == "ideal" else str(args.actuators)


def _up(args: argparse.Namespace) -> int:
    from armscale.deploy.config import ConfigError
    from armscale.deploy.deployment import load_deployment
    from armscale.deploy.supervisor import Supervisor
    from armscale.shared.service import configure_logging
    from armscale.shared.zenoh_session import ZenohUnavailableError

    try:
        # The whole deployment, robot and motors included, is checked here: a bad one would otherwise
        # start the router and every service only for each of them to exit with the same error.
        config = load_deployment(args.config).config
    except ConfigError as e:
        raise UsageError(str(e)) from e
    if args.connect is not None:
        config = _external_router(config, args.connect)
    from armscale.shared.realtime import apply_realtime

    apply_realtime(config.realtime.get("supervisor"), configure_logging("supervisor"))
    connect = "" if args.connect is None and config.zenoh.connect == [DEFAULT_ENDPOINT] else \
        f" --connect {config.zenoh.connect[0]}"
    try:
        return Supervisor(config, config_path=args.config,
                          ready_hint=f"try: armscale mass{connect}  (or armscale watch)").run_until_signal()
    except ZenohUnavailableError as e:
        raise UsageError(str(e)) from e


def _external_router(config: DeploymentConfig, endpoint: str) -> DeploymentConfig:
    """``config`` with no router of its own: every service (and the supervisor's beat) joins ``endpoint``."""
    if config.supervisor.router_security is not None:
        raise UsageError("--connect: a hardened deployment runs its own router (supervisor.router_security)")
    data = config.model_dump()
    data["supervisor"]["router_listen"] = []
    data["zenoh"]["connect"] = [endpoint]
    try:
        return DeploymentConfig.model_validate(data)
    except ValidationError as e:
        raise UsageError(f"--connect: {e.errors()[0]['msg']}") from e


def _deployment(args: argparse.Namespace) -> DeploymentConfig:
    from armscale.deploy.config import ConfigError, load_config

    try:
        config = load_config(args.config)
        if args.robot is not None:
            config = config.model_copy(update={"robot": args.robot})
            load_profile(args.robot)
    except (ConfigError, ProfileError) as e:
        raise UsageError(str(e)) from e
    return config


def _demo(args: argparse.Namespace) -> int:
    from armscale.deploy.client import StackUnavailableError
    from armscale.deploy.demo import DemoOptions, DemoRefusedError, on_a_port_of_its_own, run_demo
    from armscale.deploy.emulated_bus import EmulatedBusError
    from armscale.shared.zenoh_session import ZenohUnavailableError

    if not 0.0 <= args.mass <= 100.0 or not math.isfinite(args.mass):
        raise UsageError(f"--mass must be between 0 and 100 kg, got {args.mass}")
    if args.plot.suffix.lower() != ".png":
        raise UsageError(f"--plot must name a .png file, got {args.plot}")
    recording_commands.check_writable(args.record, ".mcap", "--record")
    if args.calibrate is not None and not (math.isfinite(args.calibrate) and 0.0 < args.calibrate <= 100.0):
        raise UsageError(f"--calibrate must be a reference mass in (0, 100] kg, got {args.calibrate}")
    if args.calibrate is not None and args.actuators == "ideal":
        raise UsageError("--calibrate needs --actuators m1..m6 (ideal actuators have no servo friction to weigh with)")
    config = _deployment(args)
    if args.config is None:  # the embedded deployment's port is `armscale up`'s: the demo takes one of its own
        config = on_a_port_of_its_own(config)
    from armscale.shared.realtime import apply_realtime
    from armscale.shared.service import configure_logging

    # This process runs the supervisor, and its router carries every message of the loop: as `armscale up` does.
    apply_realtime(config.realtime.get("supervisor"), configure_logging("supervisor"))
    try:
        summary = run_demo(config, DemoOptions(mass_kg=args.mass, gateway=args.gateway, actuators=args.actuators,
                                               plot=args.plot, live=sys.stderr.isatty(), tare_file=args.tare_file,
                                               record=args.record, calibrate_kg=args.calibrate))
    except (ZenohUnavailableError, StackUnavailableError) as e:
        raise UsageError(str(e)) from e
    except ValidationError as e:  # the calibration kept beside --record: its name is too long for the estimates
        raise UsageError(f"--record: {_describe(e)}") from e
    except DemoRefusedError as e:
        sys.stderr.write(f"armscale demo: {e}\n")
        return EXIT_REJECTED
    except EmulatedBusError as e:
        sys.stderr.write(f"armscale demo: the emulated bus failed: {e}\n")
        return 1
    sys.stdout.write(_human_summary(summary) + f"\n  plot            {args.plot}\n"
                     + (f"  recording       {args.record}\n" if args.record else ""))
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    return 0


def _router_config(args: argparse.Namespace) -> int:
    from armscale.deploy.router_config import router_config_json5

    sys.stdout.write(router_config_json5(_deployment(args)))
    return 0


def _gateway(args: argparse.Namespace) -> int:
    import tempfile

    from armscale.deploy.process import main as service_main

    config = _deployment(args)
    dynamixel = config.gateway.dynamixel.model_dump()
    dynamixel["port"] = args.port
    if args.baud is not None:
        dynamixel["baud"] = args.baud
    if args.ids is not None:
        try:
            ids = [int(part) for part in args.ids.split(",")]
        except ValueError as e:
            raise UsageError(f"--ids must be comma-separated integers, got {args.ids!r}") from e
        model = config.gateway.dynamixel.default_model
        dynamixel["joints"] = [{"id": device_id, "model": model} for device_id in ids]
    try:
        config = config.model_validate(
            {**config.model_dump(), "gateway": {**config.gateway.model_dump(), "kind": "dynamixel",
                                                "dynamixel": dynamixel}}
        )
    except ValidationError as e:
        raise UsageError(_describe(e)) from e
    with tempfile.NamedTemporaryFile("w", suffix=".json", prefix="armscale-gateway-") as handle:
        handle.write(config.model_dump_json())
        handle.flush()
        return service_main(["gateway", "--config", handle.name])


def _emulate(args: argparse.Namespace) -> int:
    from armscale.gateway.emulator import DynamixelEmulator, FaultConfig, serve_until_signal
    from armscale.gateway.sim.actuators import ActuatorConfig
    from armscale.shared.realtime import RealtimeConfig, apply_realtime
    from armscale.shared.service import configure_logging, freeze_startup_objects

    if not 0.0 <= args.mass <= 100.0 or not math.isfinite(args.mass):
        raise UsageError(f"--mass must be between 0 and 100 kg, got {args.mass}")
    try:
        faults = FaultConfig.parse(args.faults)
    except ValueError as e:
        raise UsageError(f"--faults: {e}") from e
    if args.actuators == "ideal" and args.friction_scale != 1.0:
        raise UsageError("--friction-scale needs --actuators m1..m6 (ideal actuators have no servo friction)")
    mismatch = _mismatch(args)
    try:
        actuators = ActuatorConfig(set=args.actuators, friction_scale=args.friction_scale, **mismatch)
        emulator = DynamixelEmulator(args.robot, mass_kg=args.mass, return_delay_us=args.return_delay_us,
                                     faults=faults, baud=args.baud, seed=args.seed, actuators=actuators,
                                     link_mass_spread=args.link_mass_spread,
                                     held_until_torque=args.held, wire_time=args.wire_time,
                                     models=None if args.model is None
                                     else [args.model] * len(load_profile(args.robot).grasp_pose))
    except ValidationError as e:
        raise UsageError(_describe(e)) from e
    except (ProfileError, RobotModelError, ValueError) as e:
        raise UsageError(str(e)) from e
    if args.realtime is not None and not 1 <= args.realtime <= 98:
        raise UsageError(f"--realtime must be a priority within 1-98, got {args.realtime}")
    log = configure_logging("emulator")
    apply_realtime(None if args.realtime is None else RealtimeConfig(priority=args.realtime), log)
    freeze_startup_objects()  # a full collection of the imports stalled the bus past the gateway's reply timeout
    return serve_until_signal(emulator, commands=sys.stdin if args.stdin else None)


def _client_command(args: argparse.Namespace) -> int:
    from armscale.deploy.client import StackClient, StackUnavailableError
    from armscale.shared.schemas.codec import DecodeError, decode
    from armscale.shared.schemas.report import MassReport
    from armscale.shared.zenoh_session import ZenohUnavailableError, open_session

    config = _deployment(args)
    if args.command == "goal":
        joints = len(load_profile(config.robot).grasp_pose)
        if len(args.q) != joints:
            raise UsageError(f"goal has {len(args.q)} values, {config.robot} has {joints} joints")
        if not all(math.isfinite(q) for q in args.q):
            raise UsageError(f"goal values must be finite, got {args.q}")
    if args.command == "calibrate" and (problem := calibrate_command.bad_arguments(args)) is not None:
        raise UsageError(problem)
    if args.command == "weigh" and (problem := weigh_command.bad_arguments(args)) is not None:
        raise UsageError(problem)
    if args.command in ("goal", "payload") and not 0.0 < args.timeout <= 600.0:
        raise UsageError(f"--timeout must be in (0, 600] s, got {args.timeout}")
    # A person waits for the answer: with no router there, say so within about a second, not Zenoh's 5 s.
    quick = {"connect_timeout_s": min(config.zenoh.connect_timeout_s, CLIENT_CONNECT_S)}
    settings = config.zenoh.model_copy(update=quick if args.connect is None else {**quick, "connect": [args.connect]})
    try:
        with open_session(settings) as session:
            client = StackClient(session, config.robot)
            if args.command == "mass":
                sys.stdout.write(_report_line(client.query_mass(), args.json) + "\n")
            elif args.command == "goal":
                result = client.send_goal(args.q, args.timeout)
                if args.json:
                    sys.stdout.write(json.dumps(result.model_dump()) + "\n")
                elif result.accepted:
                    sys.stdout.write(f"goal accepted: the arm is on its way to {args.q}\n")
                else:
                    sys.stdout.write(f"goal rejected: {result.reason}\n")
                return 0 if result.accepted else EXIT_REJECTED
            elif args.command == "tare":
                return tare_command.run(client, args)
            elif args.command == "calibrate":
                return calibrate_command.run(client, args, sim_gateway=config.gateway.kind == "sim")
            elif args.command == "weigh":
                return weigh_command.run(client, args)
            elif args.command == "payload":
                answer = client.send_payload(args.mass, args.com_offset, args.timeout)
                if not answer.accepted:
                    sys.stdout.write(f"payload rejected: {answer.reason}\n")
                    return EXIT_REJECTED
                done = f"holds {answer.mass_kg} kg" if answer.mass_kg else "holds nothing (released)"
                sys.stdout.write(f"payload accepted: the simulated arm now {done}\n")
            else:
                reports = session.declare_subscriber(client.keys.mass)
                try:
                    while True:
                        sample = reports.recv()
                        try:
                            report = decode(bytes(sample.payload.to_bytes()), MassReport)
                        except DecodeError:
                            continue
                        sys.stdout.write(_report_line(report, args.json) + "\n")
                        sys.stdout.flush()
                except (KeyboardInterrupt, BrokenPipeError):
                    return 0
    except (ZenohUnavailableError, StackUnavailableError) as e:
        raise UsageError(str(e)) from e
    except ValidationError as e:
        raise UsageError(_describe(e)) from e
    return 0


def _report_line(report: object, as_json: bool) -> str:
    from armscale.shared.report_text import human_line

    return json.dumps(report.model_dump()) if as_json else human_line(report)


def _payload_changes(args: argparse.Namespace) -> list[tuple[float, float]]:
    changes = []
    if args.grasp_at is not None:
        changes.append((args.grasp_at, args.mass))
    if args.release_at is not None:
        if args.grasp_at is not None and args.release_at <= args.grasp_at:
            raise UsageError(f"--release-at {args.release_at} must come after --grasp-at {args.grasp_at}")
        changes.append((args.release_at, 0.0))
    from armscale.deploy.simulate import DEFAULT_DURATION_S

    duration = DEFAULT_DURATION_S if args.duration is None else args.duration
    for time_s, _ in changes:
        if not 0.0 < time_s < duration:
            raise UsageError(f"grasp and release times must be within the run (0, {duration:g}) s, got {time_s}")
    return changes


_OPTION_OF_FIELD = {
    "mass_kg": "--mass", "com_offset": "--com-offset", "goal": "--goal", "duration_s": "--duration",
    "seed": "--seed", "noise_counts": "--noise-counts", "param_error": "--param-error", "robot": "--robot",
    "urdf": "--urdf", "base_frame": "--base", "tip_frame": "--tip",
    "base_frame_type": "--base-type", "tip_frame_type": "--tip-type",
}


def _option_at_fault(args: argparse.Namespace, error: ProfileError | RobotModelError) -> str:
    """The simulate option whose value the profile or model error is about."""
    if args.urdf is None:
        return "--robot"
    return _OPTION_OF_FIELD.get(getattr(error, "field", None) or "urdf", "--urdf")


def _describe(error: ValidationError) -> str:
    first = error.errors()[0]
    field = str(first["loc"][0]) if first["loc"] else ""
    where = _OPTION_OF_FIELD.get(field, field or "input")
    value = first.get("input")
    shown = f" (got {value})" if isinstance(value, int | float | str) else ""
    return f"{where}: {first['msg']}{shown}"


def _human_summary(summary: dict[str, object]) -> str:
    def fmt(value: object, unit: str = "", digits: int = 3) -> str:
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            return "n/a"
        return f"{value:.{digits}f}{unit}" if isinstance(value, float) else f"{value}{unit}"

    lines = [
        f"robot {summary['robot']}, method {summary['method']}"
        + (f", seed {summary['seed']}" if "seed" in summary else ""),
        f"  true mass       {fmt(summary['true_mass_kg'], ' kg')}",
        f"  estimated mass  {fmt(summary['estimated_mass_kg'], ' kg', 4)} ± {fmt(summary['std_kg'], ' kg', 4)}"
        f"  (error {fmt(summary['error_pct'], '%', 2)})",
        f"  arm at rest at  {fmt(summary['stop_time_s'], ' s', 2)}",
        *([f"  tracking error  {fmt(summary['max_tracking_error_rad'], ' rad', 3)} at most"
           f" ({summary.get('controller', 'n/a')} controller)"] if "max_tracking_error_rad" in summary else []),
        f"  settled (±2%)   {fmt(summary['settle_time_s'], ' s after rest', 2)}",
        f"  overshoot       {fmt(summary['overshoot_pct'], '%', 1)}",
    ]
    lines.append(f"  report          {summary['report_state']} ({summary['final_reason']})")
    if "low_kg" in summary:
        high = summary.get("high_kg")
        top = "unbounded" if high is None else fmt(high, " kg")
        lines.append(f"  friction bounds {fmt(summary['low_kg'])} … {top}  (the masses servo model "
                     f"{summary['friction_bounds']}'s friction leaves possible)")
    if "tare" in summary:
        covers = {True: "applied at this pose", False: "does not cover this pose: weighed without it",
                  None: ""}[summary.get("tare_covers_pose")]  # type: ignore[index]
        lines.append(f"  tare            {summary['tare']}" + (f" ({covers})" if covers else ""))
        lines.append(f"  calibration     {summary.get('calibration', 'none')}")
    if "gesture_start_s" in summary:
        lines.append(f"  gesture         joints {summary['gesture_joints']}, {fmt(summary['gesture_start_s'], ' s', 2)}"
                     f" to {fmt(summary['gesture_end_s'], ' s', 2)}: weighed {fmt(summary['weighed_kg'], ' kg', 4)}"
                     f" ± {fmt(summary['weighed_std_kg'], ' kg', 4)}, within ±2% "
                     f"{fmt(summary['settle_after_gesture_s'], ' s after its end', 2)}, settled "
                     f"{fmt(summary['report_settled_after_gesture_s'], ' s after it', 2)}")
    if summary.get("catalog_match") is not None:
        probability = fmt(summary.get("catalog_probability"), "", 2)
        lines.append(f"  catalog match   {summary['catalog_match']} (p = {probability})")
    for event in summary.get("events") or []:
        lines.append(f"  {event['kind']:<8} at {event['time_s']:.2f} s: {event['mass_before_kg']:.3f} -> "
                     f"{event['mass_after_kg']:.3f} kg")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
