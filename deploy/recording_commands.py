"""The ``record``, ``replay`` and ``view`` commands of ``armscale`` (their code lives in record.py, replay.py,
view.py; this is their command line)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

from armscale.services.estimator.core import METHODS
from armscale.shared.profiles import load_profile, load_robot


def _cli():
    # The command line's own helpers, at call time: armscale.deploy.cli imports this module.
    from armscale.deploy import cli

    return cli


ClientOptions = Callable[[argparse.ArgumentParser], None]


def add_parsers(commands: argparse._SubParsersAction, client_options: ClientOptions) -> None:
    record = commands.add_parser(
        "record", help="record every key of a running stack to an MCAP file (raw msgpack and ROS 2 channels)",
        description="Subscribe to every key of one robot and write it to FILE.mcap: the msgpack bytes with a JSON "
        "Schema per message family, plus ROS 2 JointState, mass and /tf channels that Foxglove and Rerun show as "
        "they are. Until --duration or Ctrl-C. With --config, the deployment file the stack runs, it also stores that "
        "deployment, its tare and its servo calibration, which armscale replay then weighs with.",
    )
    record.add_argument("file", type=Path, metavar="FILE.mcap", help="the recording to write (replaced if it exists)")
    record.add_argument("--duration", type=float, metavar="S", help="seconds to record (default: until Ctrl-C)")
    record.add_argument("--json", action="store_true", help="print what was recorded as JSON on the last line")
    client_options(record)
    replay = commands.add_parser(
        "replay", help="run the estimator offline over a recording and print the summary simulate prints",
        description="Feed the recorded joint_state stream, with its stamps, to the estimator and reporter as the "
        "recorded deployment configured them, and compare the result with what the live run said. Deterministic.",
    )
    replay.add_argument("file", type=Path, metavar="FILE.mcap", help="a recording of armscale record or demo --record")
    replay.add_argument("--method", choices=METHODS, help="estimation method (default: the recorded deployment's)")
    replay.add_argument("--mass", type=float, metavar="KG", help="the true mass (default: the recorded one, if any)")
    replay.add_argument("--config", type=Path, metavar="FILE", help="deployment TOML to weigh with instead")
    replay.add_argument("--all-samples", action="store_true",
                        help="feed every recorded sample, also those the live estimator skipped (default: only those "
                        "it answered, which reproduces what it said)")
    replay.add_argument("--from-start", action="store_true",
                        help="feed every recorded sample (default: from the first the live estimator answered)")
    replay.add_argument("--plot", type=Path, metavar="FILE.png", help="write the figure to a PNG")
    replay.add_argument("--json", action="store_true", help="print the summary as JSON on the last line")
    view = commands.add_parser(
        "view", help="serve a running stack live to Foxglove (WebSocket on 127.0.0.1; needs armscale[view])",
        description="A Foxglove WebSocket server streaming the ROS 2 channels of armscale record live, with the "
        "URDF on /robot_description and /tf for the 3D panel. Open ws://127.0.0.1:PORT in Foxglove. Until Ctrl-C.",
    )
    view.add_argument("--port", type=int, default=8765, help="WebSocket port on 127.0.0.1 (default 8765)")
    client_options(view)


def check_writable(path: Path | None, suffix: str, option: str) -> None:
    if path is None:
        return
    if path.suffix.lower() != suffix:
        raise _cli().UsageError(f"{option} must name a {suffix} file, got {path}")
    if not path.parent.resolve().is_dir():
        raise _cli().UsageError(f"{option}: no such directory: {path.parent}")


def record(args: argparse.Namespace) -> int:
    from armscale.deploy.record import McapRecorder, deployment_attachments, record_for
    from armscale.shared.zenoh_session import ZenohUnavailableError, open_session

    check_writable(args.file, ".mcap", "FILE")
    if args.duration is not None and not 0.0 < args.duration <= 86400.0:
        raise _cli().UsageError(f"--duration must be in (0, 86400] s, got {args.duration}")
    config = _cli()._deployment(args)
    settings = config.zenoh if args.connect is None else config.zenoh.model_copy(update={"connect": [args.connect]})
    profile = load_profile(config.robot)
    # Only a deployment the user named is the one the stack runs: the embedded defaults would mislead a replay.
    attachments = None if args.config is None else deployment_attachments(
        config.model_dump_json(), config.estimator_service.tare_path(config.robot),
        config.estimator_service.calibration_path(config.robot))
    try:
        with open_session(settings) as session, McapRecorder(args.file, profile, load_robot(profile),
                                                              {"source": "armscale record"}, attachments) as recorder:
            sys.stderr.write(f"recording armscale/{config.robot}/** to {args.file} (Ctrl-C stops)\n")
            record_for(session, recorder, args.duration, progress=sys.stderr.isatty())
    except ZenohUnavailableError as e:
        raise _cli().UsageError(str(e)) from e
    except OSError as e:
        raise _cli().UsageError(f"cannot write {args.file}: {e.strerror or e}") from e
    stats = recorder.stats
    raw = {topic: count for topic, count in stats.messages.items() if not topic.startswith("/")}
    if not raw:
        sys.stderr.write(f"armscale record: nothing came on armscale/{config.robot}/** "
                         "(is the stack up, and is the robot name right?)\n")
    sys.stdout.write(f"recorded {stats.total} messages over {stats.duration_s:.1f} s to {args.file}\n")
    for topic, count in sorted(raw.items()):
        sys.stdout.write(f"  {topic:<40} {count}\n")
    if args.json:
        sys.stdout.write(json.dumps({"path": str(args.file), "duration_s": round(stats.duration_s, 3),
                                     "messages": stats.messages}) + "\n")
    return 0


def replay(args: argparse.Namespace) -> int:
    from armscale.deploy.replay import RecordingError, read_recording, replay, replay_lines

    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise _cli().UsageError(f"--plot must name a .png file, got {args.plot}")
    if args.mass is not None and (not math.isfinite(args.mass) or not 0.0 < args.mass <= 100.0):
        raise _cli().UsageError(f"--mass must be in (0, 100] kg, got {args.mass}")
    config = None if args.config is None else _cli()._deployment(args)
    try:
        result = replay(read_recording(args.file), config, args.method, args.mass, args.from_start, args.all_samples)
    except RecordingError as e:
        raise _cli().UsageError(str(e)) from e
    summary = result.summary
    if args.plot is not None:
        from armscale.deploy.plot import plot_trace

        title = f"armscale replay: {args.file.name}, {summary['robot']}, method {summary['method']}"
        try:
            plot_trace(result.trace, summary, result.true_mass_kg, str(summary["method"]), title, args.plot)
        except OSError as e:
            raise _cli().UsageError(f"cannot write {args.plot}: {e.strerror or e}") from e
    sys.stdout.write(_cli()._human_summary(summary) + "\n" + replay_lines(summary, args.plot) + "\n")
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    return 0


def view(args: argparse.Namespace) -> int:
    from armscale.shared.zenoh_session import ZenohUnavailableError

    try:
        from armscale.deploy.view import serve_until_signal
    except ImportError as e:
        raise _cli().UsageError(
            f"armscale view needs the foxglove-sdk package: pip install 'armscale[view]' ({e})") from e
    if not 0 < args.port < 65536:
        raise _cli().UsageError(f"--port must be in 1-65535, got {args.port}")
    config = _cli()._deployment(args)
    settings = config.zenoh if args.connect is None else config.zenoh.model_copy(update={"connect": [args.connect]})
    try:
        return serve_until_signal(settings, config.robot, args.port)
    except ZenohUnavailableError as e:
        raise _cli().UsageError(str(e)) from e
    except OSError as e:
        raise _cli().UsageError(f"cannot serve on 127.0.0.1:{args.port}: {e.strerror or e}") from e


HANDLERS = {"record": record, "replay": replay, "view": view}
