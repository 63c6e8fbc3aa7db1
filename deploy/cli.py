"""The ``armscale`` command.

Exit codes: 0 success, 2 bad input (one line on stderr naming the problem, never a traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from services.estimator.core import METHODS
from shared.profiles import DEFAULT_ROBOT, ProfileError, shipped_robots
from shared.robot_model import RobotModelError

EXIT_BAD_INPUT = 2


class UsageError(Exception):
    """Bad input from the command line; the message is shown as is."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="armscale", description="Feel the mass in a robot's gripper.")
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
    run = sim.add_argument_group("experiment")
    run.add_argument("--mass", type=float, default=0.25, help="object mass, kg (default 0.25)")
    run.add_argument("--com-offset", type=float, nargs=3, metavar=("X", "Y", "Z"),
                     help="object CoM in the grasp frame, m (default: the profile's grasp point)")
    run.add_argument("--goal", type=float, nargs="+", metavar="Q", help="goal pose, rad (default: the grasp pose)")
    run.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    run.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    run.add_argument("--noise-counts", type=int, help="encoder noise, ±counts (default: the profile's)")
    run.add_argument("--param-error", type=float, default=0.0, metavar="FRAC",
                     help="scale the estimator's link masses and inertias by 1+FRAC (the paper's ±0.2 study)")
    run.add_argument("--method", choices=METHODS, default="lsq", help="estimation method (default lsq)")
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "up":
            return _up(args)
    except UsageError as e:
        sys.stderr.write(f"armscale {args.command}: {e}\n")
        return EXIT_BAD_INPUT
    return EXIT_BAD_INPUT


def _simulate(args: argparse.Namespace) -> int:
    from deploy.simulate import SimulationConfig, prepare, run

    if args.urdf is not None and (args.base is None or args.tip is None):
        raise UsageError("--urdf needs --base FRAME and --tip FRAME")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise UsageError(f"--plot must name a .png file, got {args.plot}")
    try:
        config = SimulationConfig(
            robot=args.robot,
            urdf=args.urdf,
            base_frame=args.base,
            tip_frame=args.tip,
            mass_kg=args.mass,
            com_offset=tuple(args.com_offset) if args.com_offset else None,
            goal=args.goal,
            duration_s=args.duration,
            seed=args.seed,
            noise_counts=args.noise_counts,
            param_error=args.param_error,
            estimator={"method": args.method},
        )
        prepare(config)
    except ValidationError as e:
        raise UsageError(_describe(e)) from e
    except (ProfileError, RobotModelError, ValueError) as e:
        raise UsageError(str(e)) from e
    result = run(config)
    if args.plot is not None:
        from deploy.plot import plot_result

        try:
            plot_result(result, args.plot)
        except OSError as e:
            raise UsageError(f"cannot write {args.plot}: {e.strerror or e}") from e
    sys.stdout.write(_human_summary(result.summary) + "\n")
    if args.json:
        sys.stdout.write(json.dumps(result.summary) + "\n")
    return 0


def _up(args: argparse.Namespace) -> int:
    from deploy.config import ConfigError, load_config
    from deploy.supervisor import Supervisor
    from shared.service import configure_logging
    from shared.zenoh_session import ZenohUnavailableError

    try:
        config = load_config(args.config)
    except ConfigError as e:
        raise UsageError(str(e)) from e
    configure_logging("supervisor")
    try:
        return Supervisor(config, config_path=args.config).run_until_signal()
    except ZenohUnavailableError as e:
        raise UsageError(str(e)) from e


_OPTION_OF_FIELD = {
    "mass_kg": "--mass", "com_offset": "--com-offset", "goal": "--goal", "duration_s": "--duration",
    "seed": "--seed", "noise_counts": "--noise-counts", "param_error": "--param-error", "robot": "--robot",
    "urdf": "--urdf", "base_frame": "--base", "tip_frame": "--tip",
}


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
        f"robot {summary['robot']}, method {summary['method']}, seed {summary['seed']}",
        f"  true mass       {fmt(summary['true_mass_kg'], ' kg')}",
        f"  estimated mass  {fmt(summary['estimated_mass_kg'], ' kg', 4)} ± {fmt(summary['std_kg'], ' kg', 4)}"
        f"  (error {fmt(summary['error_pct'], '%', 2)})",
        f"  arm at rest at  {fmt(summary['stop_time_s'], ' s', 2)}",
        f"  settled (±2%)   {fmt(summary['settle_time_s'], ' s after rest', 2)}",
        f"  overshoot       {fmt(summary['overshoot_pct'], '%', 1)}",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
