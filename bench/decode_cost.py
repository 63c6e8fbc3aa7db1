"""What the strict wire codec costs per control-loop message, against the period at 250, 500 and 1000 Hz.

For each loop key's message (``joint_state``, ``estimate/state``, ``torque_command``; 7 joints, as the stack
puts them), each timed on its own over ``--number`` calls, best of ``--repeat`` (the least disturbed by other
load), in CPU time of this thread (``time.thread_time``), so a loaded machine's waits are not counted:

* ``unpack us``: ``msgpack.unpackb`` alone, with the codec's bounds;
* ``decode us``: ``codec.decode``: the size check, the unpack and the strict pydantic validation (types,
  bounds, joint counts, unknown keys);
* ``encode us``: building the message (validated too) from lists and ``codec.encode``, as a service puts it.

``loop % at R Hz``: one decode plus one encode of every loop message (each is put once and read once per
sample), as a share of the period at R Hz.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import msgpack
from _common import Column, emit

from armscale.shared.schemas.codec import decode, encode
from armscale.shared.schemas.command import TorqueCommand
from armscale.shared.schemas.estimate import StateEstimate
from armscale.shared.schemas.joint_state import JointState

N = 7
Q = [0.1 * j + 0.0123456789 for j in range(N)]
MESSAGES: dict[str, Callable[[], Any]] = {
    "joint_state": lambda: JointState(stamp=12.345678, seq=3086, q=Q, tau=Q),
    "estimate/state": lambda: StateEstimate(stamp=12.345678, seq=3086, q=Q, dq=Q, payload_mass_kg=0.25),
    "torque_command": lambda: TorqueCommand(answers_stamp=12.345678, answers_seq=3086, tau=Q, payload_mass_kg=0.25),
}
RATES = (250, 500, 1000)
COLUMNS = [
    Column("key", "key"),
    Column("bytes", "bytes", "d"),
    Column("unpack_us", "unpack us", ".2f"),
    Column("decode_us", "decode us", ".2f"),
    Column("encode_us", "encode us", ".2f"),
    *(Column(f"loop_pct_{r}", f"loop % at {r} Hz", ".2f") for r in RATES),
]


def best_us(call: Callable[[], Any], number: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.thread_time()
        for _ in range(number):
            call()
        best = min(best, time.thread_time() - t0)
    return 1e6 * best / number


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--number", type=int, default=20000, help="calls per timing (20000)")
    parser.add_argument("--repeat", type=int, default=5, help="timings, the best kept (5)")
    parser.add_argument("--json", action="store_true", help="print a JSON list of rows instead of a table")
    args = parser.parse_args()
    rows: list[dict[str, Any]] = []
    for key, build in MESSAGES.items():
        message = build()
        payload = encode(message)
        cls = type(message)
        rows.append({
            "key": key, "bytes": len(payload),
            "unpack_us": best_us(lambda p=payload: msgpack.unpackb(p, raw=False, max_bin_len=0), args.number,
                                 args.repeat),
            "decode_us": best_us(lambda p=payload, c=cls: decode(p, c, N), args.number, args.repeat),
            "encode_us": best_us(lambda b=build: encode(b()), args.number, args.repeat),
        })
    loop_us = sum(r["decode_us"] + r["encode_us"] for r in rows)
    for rate in RATES:
        share = 100.0 * loop_us * rate / 1e6
        for row in rows:
            row[f"loop_pct_{rate}"] = share
    emit(rows, COLUMNS, args.json, f"Wire codec cost per loop message ({N} joints); the loop's three messages: "
         f"{loop_us:.1f} us per sample")


if __name__ == "__main__":
    main()
