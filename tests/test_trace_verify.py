"""`qnash replay --verify` and `qnash info` on real recordings of real `qnash up` runs."""

import json

import msgpack
import pytest

from qnash import wire
from qnash.config import load
from qnash.traces.recover import rewrite
from qnash.wire import topic_kind
from tests.conftest import CONFIGS, cli_json, run_cli
from tests.emulation import decisions
from tests.trace_recordings import messages, official_reader_check, recording

# every test here reads real recordings (qnash up runs): not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    return recording("paper", tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def realtime(tmp_path_factory):
    return recording("realtime", tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def nodos(tmp_path_factory):
    return recording("nodos", tmp_path_factory.getbasetemp())


def verify(path):
    p = run_cli("replay", path, "--verify")
    assert "Traceback" not in p.stderr, p.stderr
    if p.returncode:
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr  # one line says what is wrong
    return p


def verify_json(path) -> tuple[int, dict]:
    p = run_cli("replay", path, "--verify", "--json")
    assert "Traceback" not in p.stderr, p.stderr
    return p.returncode, json.loads(p.stdout)


def tampered(src, dst, message=None, metadata=None):
    rewrite(src, dst, message=message, metadata=metadata)
    return dst


def rounds_with(path, decision) -> list[int]:
    return [k for _, kind, _, _, d in messages(path) if kind == "round"
            for k, code in [msgpack.unpackb(d)] if code == decision]


def test_lockstep_paper_recording_verifies(paper):
    path, res = paper
    assert res["decisions"]["jammed"] > 0 and res["decisions"]["delivered"] > 0
    p = verify(path)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(f"verified {res['rounds']} rounds ")
    rc, out = verify_json(path)
    assert rc == 0 and out["verified"] and out["complete"]
    n, k = len(res["x_final"]), res["rounds"]
    m = out["messages"]
    assert {key: m[key] for key in ("rx", "state", "round")} == {"rx": n * k, "state": n * k,
                                                                  "round": k}
    # tx of every delivered round, plus the first round of each stretch of DoS
    assert m["tx"] % n == 0 and n * res["decisions"]["delivered"] < m["tx"] < n * k


def test_realtime_recording_verifies(realtime):
    path, res = realtime
    rc, out = verify_json(path)
    assert rc == 0, out
    assert out["rounds"] == res["rounds"] == 200


def test_one_flipped_integer_in_one_rx_fails_at_exactly_that_round_and_player(paper, tmp_path):
    path, _ = paper
    delivered = rounds_with(path, wire.DELIVERED)
    k, player = delivered[len(delivered) // 2], 3
    flipped = {}

    def flip(topic, data):
        if topic_kind(topic) == ("rx", player):
            rk, bundle = msgpack.unpackb(data)
            if rk == k:
                l, q = bundle[1]  # the second neighbour's message, its third integer
                q[2] += 1 if q[2] < 0 else -1  # stays within [-R, R]
                flipped["l"] = l
                return wire.rx(rk, bundle)
        return data

    bad = tampered(path, tmp_path / "flipped.mcap", message=flip)
    l = flipped["l"]
    field = f"Q_{l}" if l == 3 else f"Q_{l},3"
    p = verify(bad)
    assert p.returncode == 1
    assert f"round {k}, player {player}: rx {field} (from player {l})" in p.stderr
    rc, out = verify_json(bad)
    assert (rc, out["verified"], out["round"], out["player"]) == (1, False, k, player)
    assert out["field"] == f"rx.{field} (from player {l})"


def test_a_corrupt_state_is_named(paper, tmp_path):
    def corrupt(topic, data):
        st = json.loads(data) if topic_kind(topic)[0] == "state" else None
        if st and (st["id"], st["k"]) == (2, 33):
            return json.dumps({**st, "x": 0.0}).encode()
        return data

    p = verify(tampered(paper[0], tmp_path / "state.mcap", message=corrupt))
    assert p.returncode == 1
    assert "round 33, player 2: state x is 0.0 in the recording" in p.stderr


def test_a_missing_message_is_named(paper, tmp_path):
    k = min(k for k, code in decisions(paper[0]).items() if k >= 500 and code == 0)

    def drop(topic, data):
        return None if topic_kind(topic) == ("tx", 4) and msgpack.unpackb(data)[1] == k else data

    p = verify(tampered(paper[0], tmp_path / "dropped.mcap", message=drop))
    assert p.returncode == 1 and f"round {k}, player 4: no tx of player 4 recorded" in p.stderr


def test_a_missing_decision_is_named_not_blamed_on_the_config(paper, tmp_path):
    """A hole of rounds (their decision, rx and tx gone, as when the recorder's link lapsed
    and nobody resent them): verify names the first, it does not say "config altered"."""
    k = 700

    def drop(topic, data):
        kind = topic_kind(topic)[0]
        if kind == "round":
            return None if k <= msgpack.unpackb(data)[0] < k + 50 else data
        return data

    p = verify(tampered(paper[0], tmp_path / "hole.mcap", message=drop))
    assert p.returncode == 1
    assert f"round {k}: no decision of the medium recorded" in p.stderr, p.stderr
    assert "config altered" not in p.stderr


@pytest.mark.parametrize("name, why", [("qnash.config", "no config"),
                                       ("qnash.dos", "no DoS schedule")])
def test_missing_config_or_schedule_is_reported(paper, tmp_path, name, why):
    bad = tampered(paper[0], tmp_path / "missing.mcap",
                   metadata=lambda n, m: None if n == name else m)
    p = verify(bad)
    assert p.returncode == 1 and why in p.stderr and name in p.stderr, p.stderr


def _edit_toml(old, new):
    def edit(name, m):
        if name == "qnash.config":
            assert old in m["toml"]
            m["toml"] = m["toml"].replace(old, new)
        return m
    return edit


def _edit_intervals(name, m):
    if name == "qnash.dos":
        iv = json.loads(m["intervals"])
        iv[1][1] += 0.5  # one DoS interval half a second longer
        m["intervals"] = json.dumps(iv)
    return m


@pytest.mark.parametrize("edit, why", [
    (_edit_intervals, "schedule altered"),  # the recorded intervals, not the config's
    (_edit_toml("duration_s = 1465.0", "duration_s = 1400.0"), "schedule altered"),
    (_edit_toml("seed = 2023", "seed = 7"), "config altered"),
    (_edit_toml("h = 0.44", "h = 0.40"), "config altered"),  # only the computation changes
    (_edit_toml("gamma1 = 0.9992", "gamma1 = 0.9991"), "config altered"),
    (_edit_toml("[run]", "[run]\nnonsense = 1"), "config is unusable"),
])
def test_altered_config_or_schedule_is_reported(paper, tmp_path, edit, why):
    p = verify(tampered(paper[0], tmp_path / "altered.mcap", metadata=edit))
    assert p.returncode == 1 and why in p.stderr, p.stderr


def test_a_decision_against_the_schedule_is_reported(paper, tmp_path):
    path, _ = paper
    k = rounds_with(path, wire.JAMMED)[0]

    def deliver(topic, data):
        if topic_kind(topic)[0] == "round" and msgpack.unpackb(data)[0] == k:
            return wire.round_(k, wire.DELIVERED)
        return data

    p = verify(tampered(path, tmp_path / "decision.mcap", message=deliver))
    assert p.returncode == 1 and f"round {k}: " in p.stderr and "schedule" in p.stderr


def test_the_official_reader_opens_every_recording_and_states_match_their_schema(paper, realtime,
                                                                               nodos):
    for path, res in (paper, realtime, nodos):
        assert official_reader_check(path, len(res["x_final"])) == res["rounds"]


def test_info_describes_the_recording(paper):
    path, res = paper
    d = cli_json("info", path)
    assert d["complete"] and d["finished"] and d["mode"] == "lockstep"
    assert d["rounds"] == d["recorded_rounds"] == res["rounds"]
    assert d["decisions"] == res["decisions"]
    assert d["dos_share"] == pytest.approx(res["decisions"]["jammed"] / res["rounds"])
    assert d["players"] == [1, 2, 3, 4, 5] and d["config"]["dos"] == "random"
    assert d["error_final"] == res["error_final"] and d["x_final"] == res["x_final"]
    assert d["messages"] == sum(ch["messages"] for ch in d["channels"]) == sum(
        1 for _ in messages(path))
    state = [ch for ch in d["channels"] if ch["encoding"] == "json"]
    assert len(state) == 5 and all(ch["messages"] == res["rounds"] for ch in state)
    assert 0 < d["duration_s"] < res["wall_s"] + 30
    p = run_cli("info", path)
    assert p.returncode == 0 and "channels (" in p.stdout and "DoS share" in p.stdout
    # its make-up, as `mcap info` shows it, and what wrote it
    assert d["made_by"] == "emulation" and d["compression"] == ["zstd"] and d["chunks"] >= 1
    assert d["bytes"] == path.stat().st_size and d["start_ns"] <= d["end_ns"]
    lines = p.stdout.splitlines()
    assert f"  file             {d['bytes'] / 1e6:.1f} MB, {d['chunks']} chunks (zstd)" in lines
    assert "  made by          an emulation (players, jammer, coordinator over Zenoh)" in lines
    assert any(line.startswith("  start, end       20") for line in lines), p.stdout


def test_info_says_what_wrote_the_file(tmp_path):
    """simulate --out and an export, each said as such (an emulation: above)."""
    from qnash.simulator.simrecord import record

    sim, view = tmp_path / "sim.mcap", tmp_path / "view.mcap"
    record(load(CONFIGS / "paper.toml"), 300, sim)
    assert run_cli("export", sim, "--foxglove", view).returncode == 0
    said = {}
    for f in (sim, view):
        p = run_cli("info", f)
        assert p.returncode == 0, p.stderr
        said[f.name] = next(ln for ln in p.stdout.splitlines() if ln.startswith("  made by"))
        assert cli_json("info", f)["compression"] == ["zstd"]
    assert said == {
        "sim.mcap": "  made by          qnash simulate --out (one process, in-memory medium)",
        "view.mcap": "  made by          qnash export (a Foxglove view of a recording)"}
    assert cli_json("info", view)["start_ns"] == 0  # a lockstep export's time is k Delta


def _nudged_x_star(by):
    """The summary's x* (and error_final with it) moved: by(v) for each entry."""
    def edit(name, m):
        if name == "qnash.summary":
            s = json.loads(m["json"])
            s["x_star"] = [by(v) for v in s["x_star"]]
            m["json"] = json.dumps(s)
        return m
    return edit


def test_x_star_from_another_machines_lapack_verifies(paper, tmp_path):
    """x* is solved by LAPACK, whose kernel (chosen per CPU) may round the last bit another
    way: a recording of another machine differs there alone (tests/fixtures' v1 recordings
    on this one's AVX-512 kernel: 11.538461538461537 for ...538). One ulp verifies; an x*
    that is another game's does not."""
    import numpy as np

    ulp = verify(tampered(paper[0], tmp_path / "ulp.mcap",
                          metadata=_nudged_x_star(lambda v: float(np.nextafter(v, np.inf)))))
    assert ulp.returncode == 0, ulp.stderr
    off = verify(tampered(paper[0], tmp_path / "off.mcap",
                          metadata=_nudged_x_star(lambda v: v * (1 + 1e-9))))
    assert off.returncode == 1 and "config altered: the summary's x_star is" in off.stderr, \
        off.stderr


def test_a_cut_short_run_explains_its_two_round_counts(tmp_path):
    """After a Ctrl-C, info said 2141 rounds recorded and --verify 'verified 2110 rounds':
    the verify line now says what the other number is (the last states never came)."""
    src, cut = tmp_path / "run.mcap", tmp_path / "cut.mcap"
    assert run_cli("simulate", CONFIGS / "paper.toml", "--rounds", 300, "--out", src).returncode == 0
    # no summary (the run was cut short) and player 3's states from round 290 on never came
    rewrite(src, cut, message=lambda topic, data: None if topic.endswith("/state/3") and
            json.loads(data)["k"] >= 290 else data,
            metadata=lambda name, m: None if name == "qnash.summary" else m)
    info = run_cli("info", cut)
    assert "  rounds recorded  300 of 300 (Delta = 0.01 s)" in info.stdout.splitlines(), info.stdout
    v = run_cli("replay", cut, "--verify")
    assert v.returncode == 0, v.stderr
    assert v.stdout.startswith(
        "verified 290 rounds of 300: the run was cut short (no summary); these are the rounds it "
        "holds whole, of the 300 whose decision it holds (info's rounds recorded): from round "
        "290 on, 10 lack messages that never reached the recorder ("), v.stdout
    whole = run_cli("replay", src, "--verify").stdout
    assert whole.startswith("verified 300 rounds (") and "decision" not in whole, whole
