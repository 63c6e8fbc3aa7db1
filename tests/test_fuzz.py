"""Bad input on the wire: the decoder rejects it with DecodeError and nothing else, and a live stack
flooded with it on every key it decodes counts every message, stays up and goes on weighing."""

from __future__ import annotations

import contextlib
import importlib.util
import platform
import random
import re
import subprocess
import sys
import time
from collections import Counter
from datetime import timedelta
from pathlib import Path

import msgpack
import pytest
import zenoh
from fuzz_corpus import (
    ALL_SCHEMAS,
    BRIDGE_ONLY,
    N_JOINTS,
    ROS_SUBSCRIPTIONS,
    TARGETS,
    UNDECODED_QUERYABLES,
    Category,
    categories_for,
    payloads,
    seeded_corpus,
    template,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from needs import require
from stack_helpers import GRASP_POSE, free_port, plain_session, stack_config

import armscale.gateway
import armscale.services
from armscale.deploy.client import SERVICES, StackClient
from armscale.deploy.supervisor import Supervisor
from armscale.shared.keys import Keys
from armscale.shared.schemas.base import WireMessage
from armscale.shared.schemas.codec import REJECT_LOG_INTERVAL_S, DecodeError, decode, encode
from armscale.shared.schemas.joint_state import JointState
from armscale.shared.schemas.report import MassReport
from armscale.shared.schemas.tare import TareRequest, TareResult

ROOT = Path(__file__).resolve().parent.parent

# A decode is microseconds to a few milliseconds; one that takes this long is a hang in the making.
DECODE_DEADLINE = timedelta(milliseconds=500)


def _schema_id(schema: type[WireMessage]) -> str:
    return schema.__name__


# -- the decoder alone ----------------------------------------------------------------------------


@pytest.mark.parametrize("schema", ALL_SCHEMAS, ids=_schema_id)
def test_every_template_is_a_valid_message(schema):
    """What each category breaks starts valid, so the break is what gets it rejected; and every field
    is set, so that wrong types are drawn for each field's own type (a new field must be added)."""
    message = decode(msgpack.packb(template(schema)), schema, N_JOINTS)
    assert message.model_dump(mode="python") == template(schema)
    assert None not in template(schema).values()


INVALID_CASES = [(s, c) for s in ALL_SCHEMAS for c in categories_for(s) if c is not Category.RANDOM_BYTES]


@pytest.mark.parametrize(("schema", "category"), INVALID_CASES,
                         ids=[f"{s.__name__}-{c}" for s, c in INVALID_CASES])
@settings(max_examples=40, deadline=DECODE_DEADLINE, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_invalid_category_is_rejected_with_one_line(schema, category, data):
    payload = data.draw(payloads(category, schema), label="payload")
    with pytest.raises(DecodeError) as rejected:
        decode(payload, schema, N_JOINTS)
    assert "\n" not in str(rejected.value)


_MSGPACK_SCALARS = (
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=40)
)
_MSGPACK_VALUES = (
    _MSGPACK_SCALARS | st.lists(_MSGPACK_SCALARS, max_size=70) | st.lists(st.floats(), min_size=1, max_size=70)
    | st.dictionaries(st.text(max_size=8), _MSGPACK_SCALARS, max_size=3) | st.lists(st.lists(st.floats()), max_size=3)
)


def _anything_for(schema: type[WireMessage]) -> st.SearchStrategy[bytes]:
    """Random bytes, or maps with the schema's own keys (and some others) holding any msgpack value:
    bytes alone seldom get past msgpack to the validation behind it."""
    keys = st.sampled_from(sorted(schema.model_fields)) | st.text(max_size=8)
    maps = st.dictionaries(keys, _MSGPACK_VALUES, max_size=len(schema.model_fields) + 1)
    return st.binary(max_size=512) | maps.map(lambda m: msgpack.packb(m, use_bin_type=True))


@pytest.mark.parametrize("schema", ALL_SCHEMAS, ids=_schema_id)
@settings(max_examples=150, deadline=DECODE_DEADLINE)
@given(data=st.data())
def test_any_bytes_give_a_valid_message_or_decode_error(schema, data):
    payload = data.draw(_anything_for(schema), label="payload")
    try:
        message = decode(payload, schema, N_JOINTS)
    except DecodeError as e:
        assert "\n" not in str(e)
        return
    assert isinstance(message, schema)
    assert decode(encode(message), schema, N_JOINTS) == message


# -- every key a service decodes has a corpus -----------------------------------------------------

_ROS_DECLARE = re.compile(r"declare_subscriber\(\s*topic_key\(")
_DECLARE = re.compile(r"declare_(?:subscriber|queryable)\(\s*keys\.(\w+)(?:\(\s*\"([\w*]+)\"\s*\))?")


def test_the_corpus_covers_every_key_a_service_decodes():
    """A subscriber or queryable added to a service without a corpus entry fails here."""
    keys = Keys("robot")
    found: set[str] = set()
    ros_topics = 0
    for path in sorted(path for package in (armscale.gateway, armscale.services)
                       for folder in package.__path__ for path in Path(folder).rglob("*.py")):
        source = path.read_text()
        sites = _DECLARE.findall(source)
        ros_topics += len(_ROS_DECLARE.findall(source))
        assert len(sites) + len(_ROS_DECLARE.findall(source)) == \
            source.count("declare_subscriber(") + source.count("declare_queryable("), path
        for attribute, argument in sites:
            key = getattr(keys, attribute)(argument) if argument else getattr(keys, attribute)
            found.add(key.removeprefix(keys.prefix + "/"))
    assert found == {t.suffix for t in TARGETS} | set(UNDECODED_QUERYABLES) | set(BRIDGE_ONLY)
    assert ros_topics == ROS_SUBSCRIPTIONS


# -- a live stack ---------------------------------------------------------------------------------

PER_CATEGORY = 16
"""Seeded payloads per category and key (oversize: 2, one of them 1 MiB)."""
TARE_PER_CATEGORY = 4
"""Fewer for tare: each is a query answered in turn."""
FLOOD_BATCH = 16
FLOOD_PAUSE_S = 0.02
"""Between batches: the flood is meant to be rejected and counted, not to overflow the services'
inboxes (which drop the oldest message, uncounted as a reject, when full)."""
JOINT_STATE_RING = 64
_REJECT_TOTAL = re.compile(r"^\[(\w+)\] .*dropped \d+ malformed message\(s\) \((\d+) in all\)")


def _reject_totals(lines: list[str]) -> dict[str, int]:
    """service -> its latest logged running total of rejects."""
    totals: dict[str, int] = {}
    for line in list(lines):
        if match := _REJECT_TOTAL.match(line):
            totals[match[1]] = int(match[2])
    return totals


def _query(session: zenoh.Session, key: str, payload: bytes | None = None) -> bytes:
    for reply in session.get(key, payload=payload, timeout=5.0):
        if reply.ok is not None:
            return bytes(reply.ok.payload.to_bytes())
    raise AssertionError(f"no reply from {key}")


def _settled_report_after(session: zenoh.Session, key: str, stamp: float, timeout_s: float) -> MassReport:
    deadline = time.monotonic() + timeout_s
    report = None
    while time.monotonic() < deadline:
        report = decode(_query(session, key), MassReport)
        if report.stamp > stamp and report.state == "settled":
            return report
        time.sleep(0.25)
    raise AssertionError(f"no fresh settled report within {timeout_s} s; last: {report}")


def _newest_seq(subscriber: zenoh.Subscriber) -> int:
    """The newest valid joint_state's seq among those buffered (our own flood comes back to us too)."""
    seqs = [-1]
    while (sample := subscriber.try_recv()) is not None:
        with contextlib.suppress(DecodeError):
            seqs.append(decode(bytes(sample.payload.to_bytes()), JointState, N_JOINTS).seq)
    return max(seqs)


def test_live_stack_counts_every_bad_message_stays_up_and_goes_on_weighing():
    keys = Keys("justina")
    put_targets = [t for t in TARGETS if not t.query]
    (tare_target,) = [t for t in TARGETS if t.suffix == "tare"]
    puts = [(t, category, payload) for t in put_targets for category, payload in seeded_corpus(t, PER_CATEGORY)]
    random.Random(6).shuffle(puts)  # keys interleaved, as a confused or hostile peer would send them
    tare_corpus = seeded_corpus(tare_target, TARE_PER_CATEGORY)
    mass_query_payloads = [payload for _, payload in seeded_corpus(tare_target, 1)]
    flush = {t.service: t for t in put_targets}  # one key per service that puts reach

    port = free_port()
    lines: list[str] = []

    with Supervisor(stack_config(port, initial_payload_kg=0.25), log_sink=lines.append) as supervisor, \
            plain_session(port) as session:
        StackClient(session, "justina").wait_for(SERVICES, timeout_s=30)
        pids = supervisor.pids()
        # A ring buffer, not a callback: this process is also the supervisor, whose heartbeat callbacks
        # must not wait for the GIL behind our decoding.
        joint_states = session.declare_subscriber(keys.joint_state, zenoh.handlers.RingChannel(JOINT_STATE_RING))
        session.put(keys.goal, msgpack.packb({"q": GRASP_POSE}))
        before = decode(_query(session, keys.mass), MassReport)

        for start in range(0, len(puts), FLOOD_BATCH):
            for target, _, payload in puts[start:start + FLOOD_BATCH]:
                session.put(keys.key(target.suffix), payload, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(FLOOD_PAUSE_S)
        tare_replies = [decode(_query(session, keys.tare, payload), TareResult) for _, payload in tare_corpus]
        mass_replies = [decode(_query(session, keys.mass, payload), MassReport) for payload in mass_query_payloads]
        seq_after_flood = _newest_seq(joint_states)

        # A RejectCounter logs at most once per interval; one more bad message after it makes each
        # service log its running total, which then covers the whole flood.
        time.sleep(REJECT_LOG_INTERVAL_S + 0.2)
        for target in flush.values():
            session.put(keys.key(target.suffix), b"\xc1", congestion_control=zenoh.CongestionControl.BLOCK)
        expected = Counter(t.service for t, _, _ in puts) + Counter(list(flush))
        deadline = time.monotonic() + 10
        while _reject_totals(lines) != expected and time.monotonic() < deadline:
            time.sleep(0.1)
        totals = _reject_totals(lines)

        report = _settled_report_after(session, keys.mass, before.stamp, timeout_s=40)
        seq_last = _newest_seq(joint_states)
        joint_states.undeclare()
        still_running = supervisor.pids() == pids and all(pid is not None for pid in pids.values())
        restarts = sum(supervisor.restart_counts.values())

    by_key = Counter((t.suffix, str(c)) for t, c, _ in puts)
    tried = len(puts) + len(flush) + len(tare_corpus) + len(mass_query_payloads)
    rejected = sum(totals.values()) + sum(not r.ok for r in tare_replies)
    print(f"\nfuzz corpus per key and category: {dict(sorted(by_key.items()))}")
    print(f"tare queries: {Counter(str(c) for c, _ in tare_corpus)}; mass queries: {len(mass_query_payloads)}")
    print(f"inputs tried {tried}, rejected {rejected} (per service {totals}, tare {len(tare_replies)}), "
          f"answered whatever the payload {len(mass_replies)}, crashes {restarts + (not still_running)}")

    assert still_running and restarts == 0, [line for line in lines if "exited" in line or "stall" in line]
    assert totals == expected, [line for line in lines if "dropped" in line]
    assert all(not r.ok and r.error for r in tare_replies), [r for r in tare_replies if r.ok or not r.error]
    assert all(r.robot == "justina" for r in mass_replies)
    assert seq_last > seq_after_flood > 0  # the gateway published right through the flood and after it
    assert abs(report.mass_kg - 0.25) <= 0.02 * 0.25


# -- the atheris target ---------------------------------------------------------------------------

ATHERIS_RUNS = 200_000


def _fuzz_target_module():
    spec = importlib.util.spec_from_file_location("fuzz_decoder", ROOT / "fuzz" / "fuzz_decoder.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_atheris_decoder_target_finds_nothing(tmp_path):
    installed = importlib.util.find_spec("atheris") is not None
    # The test extra installs atheris only where it has wheels (pyproject.toml); elsewhere a plain skip.
    if not installed and (platform.machine() != "x86_64" or sys.version_info >= (3, 14)):
        pytest.skip("atheris is not installed and has no wheel here (pip install -e '.[fuzz]')")
    require(installed, "atheris, which the test extra installs on x86_64")
    # Seeds to mutate from: a valid message of every schema, behind the two bytes that pick it.
    target = _fuzz_target_module()
    seeds = tmp_path / "corpus"
    seeds.mkdir()
    for schema in target.SCHEMAS:
        (seeds / schema.__name__).write_bytes(target.header(schema, N_JOINTS) + msgpack.packb(template(schema)))
    proc = subprocess.run(
        [sys.executable, "fuzz/fuzz_decoder.py", f"-atheris_runs={ATHERIS_RUNS}", "-max_len=2048", str(seeds)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert re.search(rf"Done {ATHERIS_RUNS} in ", proc.stderr), proc.stderr[-2000:]


def test_a_field_name_with_a_newline_gives_a_one_line_error():
    """Found by the test above: an unknown key "\\n" put a line break into the log record."""
    with pytest.raises(DecodeError) as error:
        decode(b"\x81\xa1\n\x00", TareRequest, N_JOINTS)
    assert "\n" not in str(error.value) and "\\n" in str(error.value)
