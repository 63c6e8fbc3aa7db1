"""Write a benchmark's table into docs/results.md: the numbers there come from this script, never by hand.

Usage: ``python bench/results.py [--from FILE] mismatch [-- ARGS...]`` runs ``bench/<name>.py --json ARGS``
and puts its rows, as a Markdown table, between the markers ``<!-- bench:<name> -->`` and ``<!-- /bench:<name> -->`` in
docs/results.md (a new section at the end if there are none), with the command and the machine it ran on. The
rest of the file is left as it is. ``--from FILE`` takes the rows from a saved ``--json`` output instead.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import os
import platform
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
RESULTS = BENCH.parent / "docs" / "results.md"
TITLES = {"mismatch": "Calibrated weighing on plants unlike the estimator's (bench/mismatch.py)"}


def markdown_table(rows: list[dict[str, Any]], headers: dict[str, str]) -> str:
    """``rows`` (one dict each, the same keys) as a Markdown table under ``headers`` (a key's header, else the key);
    None is ``-``, floats keep 2 decimals."""
    if not rows:
        raise ValueError("the benchmark gave no rows")
    keys = list(rows[0])

    def cell(value: Any) -> str:
        if value is None:
            return "-"
        return f"{value:.2f}" if isinstance(value, float) else str(value)

    def escaped(text: str) -> str:
        return text.replace("|", "\\|")

    lines = ["| " + " | ".join(escaped(headers.get(k, k)) for k in keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(escaped(cell(row.get(k))) for k in keys) + " |" for row in rows]
    return "\n".join(lines)


def headers_of(name: str) -> dict[str, str]:
    """The benchmark's own column headers (its ``COLUMNS``), where it has them."""
    sys.path.insert(0, str(BENCH))
    try:
        columns = getattr(importlib.import_module(name), "COLUMNS", [])
    finally:
        sys.path.remove(str(BENCH))
    return {column.key: column.header for column in columns}


def section(name: str, rows: list[dict[str, Any]], command: str) -> str:
    machine = f"{os.cpu_count()} CPUs, {platform.machine()}, Python {platform.python_version()}"
    day = datetime.date.today().isoformat()
    return (f"<!-- bench:{name} -->\n## {TITLES.get(name, f'bench/{name}.py')}\n\n"
            f"`{command}`, {day}, on {machine}.\n\n{markdown_table(rows, headers_of(name))}\n<!-- /bench:{name} -->")


def replace_section(text: str, name: str, new: str) -> str:
    pattern = re.compile(rf"<!-- bench:{re.escape(name)} -->.*?<!-- /bench:{re.escape(name)} -->", re.S)
    if pattern.search(text):
        return pattern.sub(lambda _: new, text)
    return text.rstrip("\n") + "\n\n" + new + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name", help="the benchmark: bench/<name>.py, which must take --json")
    parser.add_argument("--from", dest="source", type=Path, help="rows from this saved --json output instead")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="arguments for the benchmark (after --)")
    args = parser.parse_args()
    args.args = args.args[1:] if args.args[:1] == ["--"] else args.args
    script = BENCH / f"{args.name}.py"
    if not script.is_file():
        parser.error(f"no benchmark {script}")
    command = " ".join(["python", f"bench/{args.name}.py", *args.args])
    if args.source is not None:
        output = args.source.read_text()
    else:
        print(f"running {command} --json ...", file=sys.stderr)
        output = subprocess.run([sys.executable, str(script), *args.args, "--json"], check=True,
                                stdout=subprocess.PIPE, text=True).stdout
    rows = json.loads(output)
    text = RESULTS.read_text() if RESULTS.is_file() else (
        "# Measured results\n\nEach section is written by `python bench/results.py <name>` from a bench run.\n")
    RESULTS.write_text(replace_section(text, args.name, section(args.name, rows, command)))
    print(f"{RESULTS}: {args.name}, {len(rows)} rows", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
