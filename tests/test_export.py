"""`qnash export FILE.mcap --foxglove OUT.mcap`: the recording as Foxglove shows it.

The export opens with the Python mcap reader and with @mcap/core in Node (the reader
Foxglove uses); every channel is json with a JSON Schema declaring its draft, and every
message validates strictly (python jsonschema with the declared draft's validator and its
format checks; Ajv strict in Node); log times are k Delta in lockstep recordings, the
recorded wall clock in real-time ones; the original file is not changed and still verifies.
"""

from __future__ import annotations

import functools
import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import jsonschema
import jsonschema.protocols
import jsonschema.validators
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from qnash import wire
from qnash.config import load
from qnash.recording import DRAFT
from qnash.simulator.inprocess import run_in_process
from qnash.simulator.simrecord import record
from qnash.traces.trace import Trace
from qnash.traces.verify import verify
from tests.conftest import CONFIGS, ROOT, cli_json, run_cli

NODE_DIR = ROOT / "tests" / "node"
ROUNDS = 500  # the paper's schedule: rounds 0..321 partly delivered, then jammed


@functools.cache  # a file is read (and validated) once however many tests look at it
def read_all(path: Path) -> tuple[dict, list]:
    """(metadata, [(topic, encoding, schema dict, log_time, decoded message), ...]) in log-time
    order, every message validated against its schema with the draft's own validator."""
    validators: dict[int, jsonschema.protocols.Validator] = {}
    out = []
    with open(path, "rb") as f:
        r = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        for schema, channel, m in r.iter_messages(log_time_order=True):
            assert schema.encoding == "jsonschema"
            if schema.id not in validators:
                s = json.loads(schema.data)
                assert s["$schema"] == DRAFT, schema.name
                cls = jsonschema.validators.validator_for(s, default=None)
                assert cls is jsonschema.Draft202012Validator
                cls.check_schema(s)
                validators[schema.id] = cls(s, format_checker=cls.FORMAT_CHECKER)
            v = (json.loads(m.data) if channel.message_encoding == "json"
                 else msgpack.unpackb(m.data))
            validators[schema.id].validate(v)
            out.append((channel.topic, channel.message_encoding, json.loads(schema.data),
                        m.log_time, v, m.data))
    return meta, out


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    """A simulated recording of the paper's scenario (DoS and deliveries) and its export."""
    d = tmp_path_factory.mktemp("export")
    cfg = load(CONFIGS / "paper.toml")
    src, out = d / "paper.mcap", d / "paper.foxglove.mcap"
    record(cfg, ROUNDS, src)
    digest = hashlib.sha256(src.read_bytes()).hexdigest()
    res = cli_json("export", src, "--foxglove", out)
    assert hashlib.sha256(src.read_bytes()).hexdigest() == digest  # the original untouched
    return cfg, src, out, res


def test_export_is_json_with_k_delta_timestamps(lockstep):
    cfg, src, out, res = lockstep
    rounds, ns = ROUNDS, round(cfg.Delta * 1e9)
    assert ns == 10_000_000
    meta, msgs = read_all(out)
    assert meta["qnash.foxglove"]["log_time"] == "k*Delta"
    assert meta["qnash.config"] == Trace(src).metadata["qnash.config"]
    assert {enc for _, enc, *_ in msgs} == {"json"}
    assert res["messages"] == len(msgs) and res["log_time"] == "k*Delta"
    by: dict[str, list] = {}
    for topic, _, _, t, v, _ in msgs:
        by.setdefault(topic, []).append((t, v))
    # every round-k message at k Delta, the state after round k (x(k+1)) at (k+1) Delta
    for topic, got in by.items():
        kind, _ = wire.topic_kind(topic)
        for t, v in got:
            k = v["k"] + 1 if kind == "state" else v["k"]
            assert t == k * ns, (topic, v)
            assert v["t"] == k * cfg.Delta  # the same instant, in seconds
    jammed = cfg.jammed(rounds)
    dos = by["qnash/default/dos"]
    assert [v["k"] for _, v in dos] == list(range(rounds))
    assert [v["dos"] for _, v in dos] == jammed.astype(int).tolist()
    assert 0 < jammed.sum() < rounds
    decided = [v["decision"] for _, v in by["qnash/default/coordinator/round"]]
    assert decided == [wire.JAMMED if j else wire.DELIVERED for j in jammed]
    conv = by["qnash/default/convergence"]
    assert [v["k"] for _, v in conv] == list(range(rounds + 1))
    assert conv[0][1]["x"] == list(cfg.game.x0) and conv[0][1]["theta"] == cfg.algo.theta0
    assert conv[-1][1]["x"] == Trace(src).summary["x_final"]
    assert conv[-1][1]["error"] == Trace(src).summary["error_final"]
    assert conv[-1][1]["log10_theta"] == pytest.approx(np.log10(conv[-1][1]["theta"]))
    q = Trace(src).summary
    assert [conv[-1][1]["q_x_min"], conv[-1][1]["q_x_max"]] == q["q_x_range"]
    assert [conv[-1][1]["q_y_min"], conv[-1][1]["q_y_max"]] == q["q_y_range"]


def test_export_carries_the_recorded_values(lockstep):
    """Decoded, the export's messages are the recording's: tx integers, rx, states (the
    state records byte for byte)."""
    cfg, src, out, _ = lockstep
    _, orig = read_all(src)  # the original's msgpack channels validate against theirs too
    _, exp = read_all(out)
    kept = [(topic, data) for topic, enc, _, _, _, data in orig if enc == "json"]
    assert kept and sorted(kept) == sorted((topic, data) for topic, _, _, _, _, data in exp
                                           if "/state/" in topic)
    orig_tx = sorted((v[0], v[1], v[2]) for topic, _, _, _, v, _ in orig if "/tx/" in topic)
    exp_tx = sorted((v["id"], v["k"], v["Q"]) for topic, _, _, _, v, _ in exp if "/tx/" in topic)
    assert orig_tx == exp_tx and len(orig_tx) > 0
    assert all(v["Q_x"] == v["Q"][v["id"] - 1] for topic, _, _, _, v, _ in exp if "/tx/" in topic)
    orig_rx = sorted((topic, v[0], json.dumps(v[1])) for topic, _, _, _, v, _ in orig
                     if topic.endswith("/rx"))
    exp_rx = sorted((topic, v["k"], json.dumps([[e["id"], e["Q"]] for e in v["from"]]
                                               if v["delivered"] else None))
                    for topic, _, _, _, v, _ in exp if topic.endswith("/rx"))
    assert orig_rx == exp_rx
    # the original's states carry t = (k + 1) Delta and it still verifies bit for bit
    states = [v for topic, _, _, _, v, _ in orig if "/state/" in topic]
    assert all(v["t"] == (v["k"] + 1) * cfg.Delta for v in states)
    assert verify(Trace(src))["rounds"] == ROUNDS


def test_export_opens_with_mcap_core_in_node_and_validates_with_ajv_strict(lockstep):
    """tests/node/read_mcap.mjs: @mcap/core's indexed reader, Ajv 2020 strict + formats."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (CI installs nodejs from Debian: .ci/run)")
    if not (NODE_DIR / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("tests/node has no node_modules: run `npm ci` in tests/node (.ci/run does)")
    cfg, src, out, res = lockstep
    for path, encodings in ((out, {"json"}), (src, {"json", "msgpack"})):
        p = subprocess.run([node, NODE_DIR / "read_mcap.mjs", path], capture_output=True,
                           text=True, timeout=300, cwd=NODE_DIR)
        assert p.returncode == 0, p.stderr
        d = json.loads(p.stdout)
        assert d["problems"] == [], d["problems"]
        assert {c["encoding"] for c in d["channels"].values()} == encodings
        assert {c["schema_encoding"] for c in d["channels"].values()} == {"jsonschema"}
        if path == out:
            assert d["messages"] == res["messages"] == d["timed"]
            assert d["off_time"] == 0 and d["out_of_order"] == 0  # log time = t = k Delta
            assert d["channels"]["qnash/default/dos"]["count"] == ROUNDS
            assert d["metadata"]["qnash.foxglove"]["log_time"] == "k*Delta"


@pytest.mark.slow
def test_a_real_time_recording_keeps_its_wall_clock(tmp_path):
    cfg = load(CONFIGS / "paper-nodos.toml")
    src, out = tmp_path / "rt.mcap", tmp_path / "rt.foxglove.mcap"
    run_in_process(cfg, 60, src, mode="realtime", run="default", log=lambda m: None)
    res = cli_json("export", src, "--foxglove", out)
    assert res["log_time"] == "recorded wall clock"
    meta, exp = read_all(out)
    assert meta["qnash.foxglove"]["log_time"] == "recorded wall clock"
    _, orig = read_all(src)
    recorded = sorted((topic, t) for topic, _, _, t, _, _ in orig)
    assert recorded == sorted((topic, t) for topic, _, _, t, _, _ in exp
                              if not topic.endswith(("/dos", "/convergence")))
    assert {topic for topic, *_ in exp} >= {"qnash/default/dos", "qnash/default/convergence"}


@pytest.mark.slow  # seven commands, each a new interpreter
def test_export_refuses_bad_paths(lockstep, tmp_path):
    _, src, out, _ = lockstep
    for target, needle in ((out, "exists; pass --force"), (src, "is FILE itself"),
                           (tmp_path, "is a directory")):
        p = run_cli("export", src, "--foxglove", target)
        assert p.returncode == 2 and p.stdout == "" and "Traceback" not in p.stderr
        assert p.stderr.startswith("qnash export: --foxglove ") and needle in p.stderr, p.stderr
    for cmd in (["export", out, "--foxglove", tmp_path / "y.mcap"], ["report", out, "--out",
                tmp_path / "r"], ["replay", out, "--verify"]):
        p = run_cli(*cmd)
        assert p.returncode == (1 if cmd[0] == "replay" else 2) and "Traceback" not in p.stderr
        assert p.stderr.strip().endswith(f"{out}: a Foxglove view (qnash export) of {src.name}, "
                                         "not a recording: use that"), p.stderr
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    p = run_cli("export", bad, "--foxglove", tmp_path / "x.mcap")
    assert p.returncode == 2 and p.stderr.strip() == f"qnash export: {bad}: not an MCAP file"


def test_a_recording_made_before_states_had_t_verifies_and_exports_with_t(lockstep, tmp_path):
    """Its state records lack t and its state schema does not ask for it: verify expects
    them so, and the export adds t as the recorder writes it now."""
    from mcap.writer import Writer

    cfg, src, _, _ = lockstep
    old = tmp_path / "old.mcap"
    with open(src, "rb") as f, open(old, "wb") as g:
        r, w = make_reader(f), Writer(g)
        w.start(profile="qnash", library="qnash")
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        schemas, channels = {}, {}
        for schema, channel, m in r.iter_messages(log_time_order=False):
            data = m.data
            if schema.name == "qnash.state":
                st = json.loads(data)
                del st["t"]
                data = json.dumps(st).encode()
            if schema.id not in schemas:
                s = json.loads(schema.data)
                if schema.name == "qnash.state":
                    s["required"].remove("t")
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                       json.dumps(s).encode())
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id])
            w.add_message(channels[channel.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()
    assert verify(Trace(old))["rounds"] == ROUNDS
    cli_json("export", old, "--foxglove", tmp_path / "old.foxglove.mcap")
    _, exp = read_all(tmp_path / "old.foxglove.mcap")
    _, new = read_all(lockstep[2])
    states = sorted(data for topic, *_, data in exp if "/state/" in topic)
    assert states and states == sorted(data for topic, *_, data in new if "/state/" in topic)


def test_the_shipped_layout_plots_fields_the_export_has(lockstep):
    """configs/foxglove-layout.json (foxglove-sdk's layout format): every series names a
    channel of the export of a run named "default" and a field its schema declares."""
    import re

    layout = json.loads((CONFIGS / "foxglove-layout.json").read_text())
    assert layout["version"] == 1
    values: list[str] = []

    def walk(node):
        if isinstance(node, dict):
            if isinstance(node.get("value"), str) and "." in node["value"]:
                values.append(node["value"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
    walk(layout["content"])
    panels = json.dumps(layout)
    for title in ("x_i(t)", "theta(t), log10", "||x(t) - x*||, log10", "DoS", "range of Q"):
        assert title in panels, title
    _, msgs = read_all(lockstep[2])
    schemas = {topic: s for topic, _, s, *_ in msgs}
    last = {topic: v for topic, _, _, _, v, _ in msgs}
    assert len(values) >= 20
    for value in values:
        topic, path = value.split(".", 1)
        m = re.fullmatch(r"(\w+)(?:\[(\d+)\])?", path)
        assert m and topic in schemas, value
        assert m[1] in schemas[topic]["properties"], value
        if m[2] is not None:
            assert int(m[2]) < len(last[topic][m[1]]), value


def test_the_separate_reading_exports_its_wider_messages(tmp_path):
    """self_estimate = "separate": each tx carries N + 1 integers (Q_ii last); the export
    reads them as the recording has them, and its messages validate."""
    cfg = load(CONFIGS / "paper-reconstructed.toml")
    src, out = tmp_path / "sep.mcap", tmp_path / "sep.foxglove.mcap"
    record(cfg, 400, src)
    cli_json("export", src, "--foxglove", out)
    _, orig = read_all(src)
    _, exp = read_all(out)
    tx = [v for topic, _, _, _, v, _ in exp if "/tx/" in topic]
    assert tx and all(len(v["Q"]) == cfg.n + 1 for v in tx)
    assert sorted((v["id"], v["k"], v["Q"]) for v in tx) == sorted(
        (v[0], v[1], v[2]) for topic, _, _, _, v, _ in orig if "/tx/" in topic)


def test_an_export_stopped_midway_leaves_no_half_file(lockstep, tmp_path):
    """A malformed message past the first chunk ends the export with one line; no OUT and no
    OUT.part are left, and an OUT that was there (--force) stays as it was. (Ctrl-C takes
    the same path: qnash.outfile.whole_file.)"""
    from qnash.traces.recover import rewrite

    _, src, out, _ = lockstep
    bad, target = tmp_path / "bad.mcap", tmp_path / "view.mcap"
    seen = [0]

    def spoil(topic: str, data: bytes) -> bytes:
        seen[0] += "/tx/" in topic
        return b"\xc1" if "/tx/" in topic and seen[0] == 200 else data
    rewrite(src, bad, message=spoil)
    p = run_cli("export", bad, "--foxglove", target)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert "is malformed" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not target.exists() and not (tmp_path / "view.mcap.part").exists()
    shutil.copy(out, target)
    before = hashlib.sha256(target.read_bytes()).hexdigest()
    p = run_cli("export", bad, "--foxglove", target, "--force")
    assert p.returncode == 2 and "is malformed" in p.stderr, p.stderr
    assert hashlib.sha256(target.read_bytes()).hexdigest() == before
    assert not (tmp_path / "view.mcap.part").exists()
