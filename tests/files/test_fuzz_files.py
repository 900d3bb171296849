"""Fuzzing everything that reads files: seeded bit rot of a real dive log through every
garbi-log subcommand, and property-based tests (hypothesis) of the MCAP reader and the
policy reader. Only the documented errors may escape: ``LogError`` from the dive-log reader,
``PolicyFileError`` from the policy reader, exit code 0 or 2 from garbi-log.

``make test`` runs a few seconds of each. ``GARBI_FUZZ_LONG=1`` runs many more cases
(about 1000 corruptions, plots on a quarter of them, and 3000 examples per property)."""

from __future__ import annotations

import io
import json
import math
import os
import random
import tempfile
import zipfile
from pathlib import Path

import mcap_files as mf
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from garbi_hil.contract import log_topics as topics
from garbi_hil.core import policy as mlp
from garbi_hil.io.policy_file import (
    Policy,
    PolicyFileError,
    load_policy,
    policy_metadata,
    save_policy,
    validate_checkpoint_state,
)
from garbi_hil.review import cli
from garbi_hil.review.mcap_records import LogError, ReadReport, iter_records
from garbi_hil.review.reader import read_dive_log

LONG = os.environ.get("GARBI_FUZZ_LONG", "") not in ("", "0")
CORRUPTIONS = 1000 if LONG else 80
PLOT_EVERY = 4 if LONG else CORRUPTIONS  # a plot costs about a second: once in make test
EXAMPLES = 3000 if LONG else 60
BASE_MESSAGES = 2000 if LONG else 500
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=not LONG, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ---------------------------------------------------------------------------------------
# Bit rot of a real dive log, through every subcommand
# ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_dive(learn, tmp_path_factory):
    """The first 500 messages of the real learn-mode dive (its metadata, camera images,
    MAVLink, a weight snapshot and the start of an episode; GARBI_FUZZ_LONG: 2000, with
    finished episodes), rewritten as is in 8 kB zstd chunks, so that a corruption lands in
    one of many chunks and every subcommand runs in milliseconds."""
    path = tmp_path_factory.mktemp("fuzz") / "small.mcap"
    with open(learn.log, "rb") as src, open(path, "wb") as dst:
        writer = Writer(dst, chunk_size=8 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="", library="garbi-hil fuzz")
        schemas, channels, n = {0: 0}, {}, 0
        for record in StreamReader(src).records:
            if isinstance(record, Schema) and record.id not in schemas:
                schemas[record.id] = writer.register_schema(record.name, record.encoding,
                                                            record.data)
            elif isinstance(record, Channel) and record.id not in channels:
                channels[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schemas[record.schema_id])
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Message) and n < BASE_MESSAGES:
                writer.add_message(channels[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
                n += 1
        writer.finish()
    log = read_dive_log(path)
    assert log.complete and len(log.messages) == BASE_MESSAGES and log.data(topics.WEIGHTS)
    return path


def chunk_contents(path: Path) -> list[tuple[int, int, int]]:
    """(start, end, messages) of every chunk, from the mcap library's index and its own
    stream reader run over each chunk's bytes."""
    data = path.read_bytes()
    with open(path, "rb") as f:
        index = make_reader(f).get_summary().chunk_indexes
    out = []
    for c in index:
        span = data[c.chunk_start_offset:c.chunk_start_offset + c.chunk_length]
        count = 0
        try:  # it raises at the end of the bytes given
            for r in StreamReader(io.BytesIO(span), skip_magic=True).records:
                count += isinstance(r, Message)
        except EndOfFile:
            pass
        out.append((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length, count))
    return out


def corrupt(data: bytes, rng: random.Random, chunks) -> tuple[bytes, int]:
    """One seeded corruption: bit flips, a burst of random bytes, a zeroed range, a cut,
    a deletion (everything after it shifts), or bit flips inside one chunk's header.
    Returns the damaged bytes and the offset of the first byte changed."""
    buf = bytearray(data)
    kind = rng.choice(["flip", "flip", "burst", "zero", "cut", "delete", "chunk header"])
    if kind == "flip":
        spots = [rng.randrange(len(buf)) for _ in range(rng.randint(1, 8))]
        for at in spots:
            buf[at] ^= 1 << rng.randrange(8)
        first = min(spots)
    elif kind == "burst":
        first = rng.randrange(len(buf))
        buf[first:first + rng.randint(1, 64)] = rng.randbytes(rng.randint(1, 64))
    elif kind == "zero":
        first = rng.randrange(len(buf))
        n = rng.randint(1, 4096)
        buf[first:first + n] = bytes(len(buf[first:first + n]))
    elif kind == "cut":
        first = rng.randrange(8, len(buf))
        del buf[first:]
    elif kind == "delete":
        first = rng.randrange(8, len(buf))
        del buf[first:first + rng.randint(1, 16)]
    else:
        start = rng.choice(chunks)[0]
        spots = [start + rng.randrange(60) for _ in range(rng.randint(1, 3))]
        for at in spots:  # opcode, length, times, sizes, CRC, compression, records length
            buf[at] ^= 1 << rng.randrange(8)
        first = min(spots)
    return bytes(buf), first


def subcommands(log: Path, out: Path, plot: bool):
    yield ["summary", str(log)]
    yield ["summary", str(log), "--json"]
    yield ["export", str(log), "--out", str(out / "csv")]
    yield ["export", str(log), "--out", str(out / "tlog"), "--format", "tlog"]
    yield ["extract-policy", str(log), "--out", str(out / "last.npz")]
    yield ["extract-policy", str(log), "--out", str(out / "best.npz"), "--which", "best"]
    yield ["recover", str(log), "--out", str(out / "fixed.mcap")]
    if plot:  # the slower ones, on some of the corruptions
        yield ["plot", str(log), "--out", str(out / "plots")]
        yield ["export", str(log), "--out", str(out / "pq"), "--format", "parquet"]


@pytest.mark.timeout(3600 if LONG else 120)
def test_bit_rot_through_every_subcommand(small_dive, tmp_path, capsys):
    """Exit 0 or 2 (one line) for every subcommand on every corruption, and recover keeps
    every message of the chunks that end before the first damaged byte."""
    data = small_dive.read_bytes()
    chunks = chunk_contents(small_dive)
    assert len(chunks) > 20 and sum(c[2] for c in chunks) == BASE_MESSAGES
    log = tmp_path / "rotten.mcap"
    outcomes: dict[str, int] = {}
    for seed in range(CORRUPTIONS):
        rotten, first = corrupt(data, random.Random(seed), chunks)
        log.write_bytes(rotten)
        out = tmp_path / f"out{seed}"
        for argv in subcommands(log, out, plot=seed % PLOT_EVERY == 0):
            code = cli.main(argv)  # an exception escaping fails the test here
            err = capsys.readouterr().err
            assert code in (0, 2), (seed, argv[0], code, err)
            assert len(err.strip().splitlines()) <= 1, (seed, argv[0], err)
            key = f"{argv[0]} {code}"
            outcomes[key] = outcomes.get(key, 0) + 1
        before = sum(n for _, end, n in chunks if end <= first)
        fixed = out / "fixed.mcap"
        if fixed.exists():
            got = read_dive_log(fixed)
            assert got.complete and not got.report.bad_chunks and not got.report.bad_records
            # (a channel whose schema was in a damaged chunk stays undecodable)
            assert not got.undecodable or got.undecodable <= read_dive_log(log).undecodable
            assert len(got.messages) >= before, (seed, first, len(got.messages), before)
        else:
            assert before == 0 or rotten[:8] != mf.MAGIC, (seed, first)
    assert outcomes.get("summary 0", 0) > CORRUPTIONS // 2, outcomes  # most stay readable
    assert outcomes.get("recover 0", 0) > CORRUPTIONS // 2, outcomes


# ---------------------------------------------------------------------------------------
# The MCAP reader, property-based
# ---------------------------------------------------------------------------------------

def read_everything(path: Path) -> None:
    """Read a file every way the review does; only LogError may escape. Check what can be
    checked whatever the file holds."""
    try:
        log = read_dive_log(path)
    except LogError:
        return
    rep = log.report
    assert 0 <= rep.read_bytes <= rep.size_bytes == path.stat().st_size
    # every message record is decoded, undecodable, or on an unknown channel
    assert len(log.messages) + log.undecodable == rep.messages
    assert log.complete == rep.complete and (rep.error is None) == (
        rep.complete and not rep.bad_chunks and not rep.bad_records)
    assert {m.topic for m in log.messages} <= set(log.channels)
    report = ReadReport(path=path)
    for _ in iter_records(path, lambda topic: topic.startswith("/a"), report,
                          validate_crc=True, attachments=True, max_chunk_bytes=1 << 16):
        pass
    assert report.size_bytes == rep.size_bytes


def base_log(compression: str) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        rows = [(f"/{'ab'[i % 2]}/{i % 3}", {"i": i, "x": [i * 0.5] * (i % 7)}, mf.T0 + i)
                for i in range(60)]
        path = mf.write_json_log(Path(tmp) / "b.mcap", rows, compression=compression,
                                 chunk_size=512, metadata={"garbi-agent": {"config": {}}})
        return path.read_bytes()


BASES = {c: base_log(c) for c in ("zstd", "lz4", "none")}
edits = st.lists(st.tuples(st.integers(0, 10 ** 6), st.integers(0, 255)), min_size=1,
                 max_size=8)


@FUZZ
@given(compression=st.sampled_from(sorted(BASES)), changes=edits,
       cut=st.one_of(st.none(), st.integers(0, 10 ** 6)))
def test_mcap_reader_on_damaged_files(compression, changes, cut):
    data = bytearray(BASES[compression])
    for at, value in changes:
        data[at % len(data)] = value
    if cut is not None:
        del data[cut % len(data):]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f.mcap"
        path.write_bytes(data)
        read_everything(path)


def records_strategy():
    u64 = st.integers(0, 2 ** 64 - 1)
    text = st.binary(max_size=12)
    small = st.integers(0, 5)
    schema = st.builds(mf.schema_record, small, text, st.sampled_from(
        [b"jsonschema", b"protobuf", b"x"]), st.binary(max_size=40))
    channel = st.builds(mf.channel_record, small, small,
                        st.sampled_from([b"/a", b"/b", b"/agent/episode", b"\xff"]),
                        st.sampled_from([b"json", b"protobuf", b"cbor"]))
    message = st.builds(mf.message_record, small, u64, st.sampled_from(
        [b"{}", b'{"event": "start"}', b"[1]", b"\x00\x01", b'{"a": NaN}', b""]))
    raw = st.builds(mf.record, st.integers(0, 255), st.binary(max_size=30))
    inner = st.lists(st.one_of(schema, channel, message, raw), max_size=6).map(b"".join)
    plain = st.builds(lambda r, d: mf.chunk(r, declared=d), inner,
                      st.one_of(st.none(), st.integers(0, 2 ** 64 - 1)))
    zstd = st.builds(lambda blocks, d: mf.chunk(mf.zstd_rle(blocks), compression=b"zstd",
                                                declared=d),
                     st.integers(1, 8), st.integers(0, 2 ** 64 - 1))
    return st.lists(st.one_of(schema, channel, message, raw, plain, zstd),
                    max_size=10).map(b"".join)


@FUZZ
@given(body=records_strategy(), closed=st.booleans())
def test_mcap_reader_on_files_no_writer_makes(body, closed):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f.mcap"
        path.write_bytes(mf.MAGIC + mf.header() + body + (mf.closing() if closed else b""))
        read_everything(path)


# ---------------------------------------------------------------------------------------
# The policy reader, property-based
# ---------------------------------------------------------------------------------------

SHAPE = mlp.PolicyShape()


def check_loaded(path: Path) -> None:
    """load_policy raises PolicyFileError or returns a policy that flies."""
    try:
        policy = load_policy(path)
    except PolicyFileError:
        return
    assert np.all(np.isfinite(policy.theta)) and policy.theta.shape == (SHAPE.n_params,)
    assert all(0 < s <= 1e4 for s in policy.obs_scale)
    assert all(-1 <= v <= 1 for v in (*policy.actions.surge, *policy.actions.yaw))
    if np.abs(policy.theta).max() < 1e150:  # (finite weights near 1e308 can overflow)
        probs = policy.probabilities([0.3, -0.2, 0.1, 0.0])
        assert np.all(np.isfinite(probs)) and math.isclose(probs.sum(), 1.0, rel_tol=1e-9)


def good_policy_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        path = save_policy(Path(tmp) / "p.npz", Policy(theta=np.linspace(-1, 1, SHAPE.n_params)),
                           {"training": {"seed": 3}})
        return path.read_bytes()


GOOD_POLICY = good_policy_bytes()


@FUZZ
@given(changes=edits, cut=st.one_of(st.none(), st.integers(0, 10 ** 5)))
def test_policy_reader_on_damaged_files(changes, cut):
    data = bytearray(GOOD_POLICY)
    for at, value in changes:
        data[at % len(data)] = value
    if cut is not None:
        del data[cut % len(data):]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.npz"
        path.write_bytes(data)
        check_loaded(path)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=6), children, max_size=4), max_leaves=12)


def leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from leaves(v, (*path, i))
    yield path


@FUZZ
@given(data=st.data())
def test_policy_reader_on_mutated_metadata(data):
    meta = policy_metadata(Policy(theta=np.zeros(SHAPE.n_params)))
    for _ in range(data.draw(st.integers(1, 3))):
        spots = list(leaves(meta))
        spot = data.draw(st.sampled_from(spots))
        value = data.draw(json_values)
        if spot == ():
            meta = value
            break
        target = meta
        for key in spot[:-1]:
            target = target[key]
        target[spot[-1]] = value
    arrays = mlp.unpack(np.linspace(-1, 1, SHAPE.n_params), SHAPE)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.npz"
        with zipfile.ZipFile(path, "w") as z:
            for name, arr in {"metadata": np.array(json.dumps(meta)), **arrays}.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, arr, allow_pickle=False)
                z.writestr(f"{name}.npy", buf.getvalue())
        check_loaded(path)


@FUZZ
@given(state=json_values, n=st.one_of(st.none(), st.integers(0, 40)))
def test_checkpoint_validation_on_anything(state, n):
    try:
        validate_checkpoint_state(state, n)
    except PolicyFileError:
        return
    rng = np.random.default_rng()
    rng.bit_generator.state = state["rng_state"]  # what the agent does next
    assert all(math.isfinite(v) for v in state["trace"])
