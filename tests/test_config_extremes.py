"""Configs that TOML allows (issue 11): every number finite and within docs/config.md's bounds, or one
line naming the key and exit code 2; a valid config whose run diverges stops with one line
naming the round and the player. Never a traceback, never garbage with exit code 0."""

import json
import math
import re
import tomllib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qnash import output
from qnash.config import MAX_PLAYERS, MAX_ROUNDS, load, parse
from qnash.errors import ConfigError, Diverged
from qnash.jammer.dos import stats
from qnash.players import design as design_mod
from qnash.players.design import design
from qnash.players.player import Players
from qnash.simulator.simulate import simulate
from tests.conftest import CONFIGS, run_cli

NAMED = re.compile(r"\[(game|graph|dos|algorithm|run)\](\.\w+(\[\d+\])*)?: ")
DIVERGED = re.compile(r"^round \d+: the state of player \d+ is not finite \([xy]_[\d,]+ = "
                      r"(inf|-inf|nan)\): the iteration diverges")
INF, NAN = math.inf, math.nan


def toml(doc: dict) -> str:
    """A TOML document of tables of numbers, strings and lists (inf and nan included)."""
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else repr(v) if math.isfinite(v) else str(v)
        if isinstance(v, list):
            return "[" + ", ".join(map(val, v)) + "]"
        return json.dumps(v) if isinstance(v, str) else str(v)
    return "".join(f"[{s}]\n" + "".join(f"{k} = {val(v)}\n" for k, v in t.items()) + "\n"
                   for s, t in doc.items())


def base(n=5, game="hvac", graph="ring", dos="none") -> dict:
    g = ({"kind": "hvac", "rho": [1.0] * n, "xd": [5.0 * (i + 1) for i in range(n)], "p0": 0.1,
          "q0": 0.0, "x0": [0.0] * n} if game == "hvac" else
         {"kind": "quadratic", "M": [[2.0 if i == j else 0.1 for j in range(n)] for i in range(n)],
          "b": [1.0] * n, "x0": [0.0] * n})
    gr = {"kind": graph} if graph != "edges" else {
        "kind": "edges", "edges": [[i, i + 1] for i in range(1, n)], "weights": [1.0] * (n - 1)}
    d = {"none": {"kind": "none"},
         "intervals": {"kind": "intervals", "intervals": [[0.5, 0.2], [1.0, 0.0]]},
         "periodic": {"kind": "periodic", "period_s": 0.37, "on_s": 0.2, "offset_s": 0.05,
                      "horizon_s": 3.0},
         "random": {"kind": "random", "transitions": 5, "duration_s": 1.0, "horizon_s": 3.0,
                    "seed": 7}}[dos]
    return {"game": g, "graph": gr, "dos": d,
            "algorithm": {"h": 0.44 if graph in ("ring", "path", "edges") else 0.1,
                          "delta": 0.001, "gamma1": 0.9992, "theta0": 1.0, "R": 262143,
                          "quantizer": "uniform"},
            "run": {"Delta": 0.01, "rounds": 300}}


def _rejected(line: str, *needles):
    assert len(line.strip().splitlines()) == 1, line
    assert "Traceback" not in line
    for n in needles:
        assert n in line, line


def _cli_rejects(tmp_path, doc, needle, cmds=("simulate", "design")):
    p = tmp_path / "c.toml"
    p.write_text(toml(doc))
    for cmd in cmds:
        r = run_cli(cmd, p, "--json")
        assert r.returncode == 2, (cmd, r.stdout, r.stderr)
        assert r.stdout == "" and "Traceback" not in r.stderr, r.stderr
        _rejected(r.stderr, "qnash: config error:", needle)


def _with(doc, section, **kv):
    doc[section].update(kv)
    return doc


def _quadratic_inf():
    d = base(game="quadratic")
    d["game"]["M"][0][1] = INF
    return d


# (a) the issue's list, through the real CLI: `simulate --json` and `design`
ISSUE = {
    "M inf": (_quadratic_inf, "[game].M[0][1]"),
    "period_s 1e-300": (lambda: _with(base(dos="periodic"), "dos", period_s=1e-300),
                        "[dos].period_s"),
    "offset_s 1e308": (lambda: _with(base(dos="periodic"), "dos", offset_s=1e308),
                       "[dos].offset_s"),
    "seed -1": (lambda: _with(base(dos="random"), "dos", seed=-1), "[dos].seed"),
    "transitions 2^63-1": (lambda: _with(base(dos="random"), "dos", transitions=2**63 - 1),
                           "[dos].transitions"),
    "p0 1e308": (lambda: _with(base(), "game", p0=1e308), "[game].p0"),
    "h 1e308": (lambda: _with(base(), "algorithm", h=1e308), "[algorithm].h"),
    "intervals nan": (lambda: _with(base(dos="intervals"), "dos", intervals=[[NAN, 5.0]]),
                      "[dos].intervals[0][0]"),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", ISSUE)
def test_the_issues_configs_are_one_line_exit_2(tmp_path, case):
    make, needle = ISSUE[case]
    _cli_rejects(tmp_path, make(), needle)


# NaN and inf anywhere, every bound: in-process (the same ConfigError the CLI prints)
def _set(doc, path, v):
    *outer, last = path
    t = doc
    for k in outer:
        t = t[k]
    t[last] = v
    return doc


ANYWHERE = [
    (("game", "rho", 2), NAN, "[game].rho[2]"), (("game", "rho", 0), 0.0, "[game].rho[0]"),
    (("game", "xd", 4), -INF, "[game].xd[4]"), (("game", "x0", 1), NAN, "[game].x0[1]"),
    (("game", "x0", 1), 1e7, "[game].x0[1]"), (("game", "q0"), INF, "[game].q0"),
    (("game", "p0"), -1e308, "[game].p0"),
    (("graph", "weights", 0), INF, "[graph].weights[0]"),
    (("graph", "weights", 2), 1e-300, "[graph].weights[2]"),
    (("algorithm", "delta"), NAN, "[algorithm].delta"),
    (("algorithm", "delta"), 1e308, "[algorithm].delta"),
    (("algorithm", "gamma1"), NAN, "[algorithm].gamma1"),
    (("algorithm", "gamma1"), 1e-300, "[algorithm].gamma1"),
    (("algorithm", "gamma1"), 1.0, "[algorithm].gamma1"),
    (("algorithm", "theta0"), -INF, "[algorithm].theta0"),
    (("algorithm", "theta0"), 1e308, "[algorithm].theta0"),
    (("algorithm", "theta0"), 1e-300, "[algorithm].theta0"),
    (("algorithm", "R"), 2**31, "[algorithm].R"), (("algorithm", "R"), 0, "[algorithm].R"),
    (("run", "Delta"), NAN, "[run].Delta"), (("run", "Delta"), 1e-300, "[run].Delta"),
    (("run", "Delta"), 1e308, "[run].Delta"),
    (("run", "rounds"), MAX_ROUNDS + 1, "[run].rounds"), (("run", "rounds"), -1, "[run].rounds"),
]


@pytest.mark.parametrize("path, v, needle", ANYWHERE, ids=lambda x: repr(x))
def test_nan_inf_and_out_of_range_anywhere(path, v, needle):
    doc = base(graph="edges")
    with pytest.raises(ConfigError) as e:
        parse(toml(_set(doc, path, v)), "c.toml")
    _rejected(str(e.value), "c.toml: ", needle)


@pytest.mark.parametrize("section, key, v, needle", [
    ("game", "b", [1.0, NAN, 1.0, 1.0, 1.0], "[game].b[1]"),
    ("game", "M", [[2.0, 0.0], [-INF, 2.0]], "[game].M[1][0]"),
    ("game", "M", [[1e7, 0.0], [0.0, 2.0]], "[game].M[0][0]"),
    ("game", "M", [[1e-7, 0.0], [0.0, 2.0]], "[game].kind: the game is not strongly monotone"),
])
def test_nan_inf_in_the_quadratic_game(section, key, v, needle):
    doc = base(game="quadratic")
    doc["game"][key] = v
    if key == "M":
        doc["game"]["b"] = doc["game"]["x0"] = [1.0, 1.0]
    with pytest.raises(ConfigError) as e:
        parse(toml(doc))
    _rejected(str(e.value), needle)


@pytest.mark.parametrize("dos, kv, needle", [
    ("periodic", {"on_s": INF}, "[dos].on_s"), ("periodic", {"horizon_s": NAN}, "[dos].horizon_s"),
    ("periodic", {"horizon_s": 1e11}, "[dos].horizon_s"),
    ("periodic", {"horizon_s": 1e10, "period_s": 1e3}, "[dos].period_s"),  # 10^7 intervals
    ("random", {"duration_s": NAN}, "[dos].duration_s"),
    ("random", {"transitions": 10**6 + 1}, "[dos].transitions"),
    ("random", {"seed": 2**63 - 1}, None),  # any seed >= 0 TOML can hold
    ("intervals", {"intervals": [[0.0, 1.0], [1.0, INF]]}, "[dos].intervals[1][1]"),
    ("intervals", {"intervals": [[1e11, 1.0]]}, "[dos].intervals[0][0]"),
    ("intervals", {"intervals": [[-1.0, 1.0]]}, "[dos].intervals[0][0]"),
])
def test_schedule_bounds(dos, kv, needle):
    text = toml(_with(base(dos=dos), "dos", **kv))
    if needle is None:
        assert parse(text).schedule.h.size == 5
        return
    with pytest.raises(ConfigError) as e:
        parse(text)
    _rejected(str(e.value), needle)


def test_player_count_is_bounded_and_design_stays_quick():
    with pytest.raises(ConfigError) as e:
        parse(toml(base(n=MAX_PLAYERS + 1)))
    _rejected(str(e.value), "[game].rho", "at most 100")
    cfg = parse(toml(base(n=MAX_PLAYERS)))
    d = design(cfg.game, cfg.graph, cfg.algo)  # the SVDs of 10^4 x 10^4 operators would take hours
    assert d.n == MAX_PLAYERS and 0 < d.H_norm < 1


def test_the_norms_by_blocks_equal_the_norms_by_svd(monkeypatch):
    rng = np.random.default_rng(1)
    n = 12
    doc = base(n=n, graph="edges")
    doc["graph"]["edges"] += [[1, n], [2, 7], [3, 9]]
    doc["graph"]["weights"] = rng.uniform(0.1, 3.0, len(doc["graph"]["edges"])).tolist()
    cfg = parse(toml(doc))
    blocks = design_mod._norms(cfg.graph, 0.3)
    monkeypatch.setattr(design_mod, "SVD_MAX_N", n)
    svd = design_mod._norms(cfg.graph, 0.3)
    assert blocks == pytest.approx(svd, rel=1e-12)


@pytest.mark.slow
def test_rounds_beyond_the_bound_by_flag(tmp_path):
    for cmd in ("simulate", "schedule", "up", "coordinator"):  # refused as a bad flag
        r = run_cli(cmd, CONFIGS / "paper-nodos.toml", "--rounds", MAX_ROUNDS + 1, "--json")
        assert r.returncode == 2 and r.stdout == "", r.stderr
        _rejected(r.stderr, f"qnash {cmd}: error: Invalid value for '--rounds'",
                  f"less than or equal to {MAX_ROUNDS}")


def _first_nonfinite(cfg, rounds):
    """(round, player) by a check after every round."""
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    jammed = cfg.jammed(rounds)
    with np.errstate(all="ignore"):
        for k in range(rounds):
            q = team.encode(k)
            team.step(k, None if jammed[k] else q)
            bad = ~np.isfinite(team.s).all(axis=1)
            if bad.any():
                return k, int(np.flatnonzero(bad)[0])
    return None


@pytest.mark.slow
@pytest.mark.parametrize("change", [{"delta": 5.0}, {"delta": 1.2}, {"delta": 1e6, "h": 1e6}])
def test_a_diverging_run_names_the_first_round_and_player(tmp_path, change):
    doc = _with(base(dos="periodic"), "algorithm", **change)
    doc["run"]["rounds"] = 3000
    cfg = parse(toml(doc))
    k, i = _first_nonfinite(cfg, 3000)
    with pytest.raises(Diverged) as e:
        simulate(cfg)
    line = str(e.value)
    assert DIVERGED.match(line), line
    assert line.startswith(f"round {k}: the state of player {i + 1} "), line
    p = tmp_path / "d.toml"
    p.write_text(toml(doc))
    r = run_cli("simulate", p, "--json")
    assert r.returncode == 2 and r.stdout == "", r.stderr
    # the schedule's 3 s end before the run's 30 s: said in a note first, then the one line
    note, error = r.stderr.splitlines()
    assert note == ("qnash: note: [dos].horizon_s = 3 s ends the DoS schedule at round 300 of "
                    "3000: no later round is jammed"), r.stderr
    _rejected(error, f"qnash: {line}")  # a run that diverged: no config error (exit 2 still)


def test_players_nonfinite_names_the_held_player():
    cfg = load(CONFIGS / "paper-nodos.toml")
    solo = Players(cfg.game, cfg.graph, cfg.algo, [3])
    assert solo.nonfinite() is None
    solo.s[0, 1] = np.nan
    assert solo.nonfinite() == 3
    line = str(Diverged.at(17, 3, solo.s[0]))
    assert line.startswith("round 17: the state of player 4 is not finite (y_4,2 = nan)")


# (b) configs from the schema with extreme values in random keys
FLOATS = st.one_of(
    st.sampled_from([INF, -INF, NAN, 0.0, -0.0, 1e308, -1e308, 1e-300, -1e-300, 5e-324, 1e-9,
                     1e-6, 1e6, -1e6, 1e9, 1e10, 1e11, 2.0**53, -1.0, 0.999999, 3.0]),
    st.floats())
INTS = st.one_of(
    st.sampled_from([0, -1, 1, 2, 2**31 - 1, 2**31, 2**63 - 1, -2**63, 10**6, 10**6 + 1,
                     MAX_ROUNDS, MAX_ROUNDS + 1]),
    st.integers(-2**63, 2**63 - 1))
INT_KEYS = {"R", "rounds", "transitions", "seed"}


def _leaves(doc):
    """Paths of the numeric leaves (vector and matrix entries too)."""
    out = []

    def walk(path, v):
        if isinstance(v, dict):
            for k, x in v.items():
                walk(path + (k,), x)
        elif isinstance(v, list):
            for j, x in enumerate(v):
                walk(path + (j,), x)
        elif not isinstance(v, str):
            out.append(path)
    walk((), doc)
    return out


@st.composite
def configs(draw):
    doc = base(n=draw(st.sampled_from([5] * 8 + [2, 3, 1])),
               game=draw(st.sampled_from(["hvac", "quadratic"])),
               graph=draw(st.sampled_from(["ring", "path", "complete", "star", "edges"])),
               dos=draw(st.sampled_from(["none", "intervals", "periodic", "random"])))
    leaves = _leaves(doc)
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(leaves))
        key = next(k for k in reversed(path) if isinstance(k, str))
        as_int = key in INT_KEYS or path[:2] == ("graph", "edges")
        right = INTS if as_int else FLOATS
        wrong = st.one_of(FLOATS if as_int else INTS, st.sampled_from(["x", True, [1.0]]))
        _set(doc, path, draw(wrong if draw(st.integers(0, 9)) == 0 else right))
    return toml(doc)


def _check(text: str) -> tuple[str, int]:
    """Rejected with one line naming a key, or design and schedule finite-or-null, and the run
    finite or Diverged: never another exception. The verdict, and the rounds run."""
    assert tomllib.loads(text)  # the generator writes valid TOML
    try:
        cfg = parse(text, "c.toml")
    except ConfigError as e:
        line = str(e)
        _rejected(line, "c.toml: ")
        assert NAMED.search(line), line
        return "rejected", 0
    json.dumps(output.json_safe(design(cfg.game, cfg.graph, cfg.algo).json()), allow_nan=False)
    rounds = min(cfg.rounds, 300)
    s = stats(cfg.schedule, rounds * cfg.Delta, cfg.Delta)
    assert all(math.isfinite(v) for v in (s.dos_duration_s, s.inv_T, s.eta, s.kappa))
    try:
        res = simulate(cfg, rounds)
    except Diverged as e:
        assert DIVERGED.match(str(e)) and "\n" not in str(e), str(e)
        return "diverged", rounds
    x = np.array(res["x_final"])
    assert np.isfinite(x).all() and math.isfinite(res["theta_final"]), res
    # summary's np.linalg.norm squares: it overflows for a finite x beyond ~1e154
    assert math.isfinite(res["error_final"]), res
    return "ran", rounds


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(configs())
def test_extreme_configs_in_process(text):
    _check(text)


@pytest.mark.slow
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(configs())
def test_extreme_configs_through_the_cli(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("x") / "c.toml"
    p.write_text(text)
    verdict, rounds = _check(text)
    for cmd in ("simulate", "design"):
        flags = ["--rounds", rounds] if cmd == "simulate" and rounds else []
        r = run_cli(cmd, p, "--json", *flags)
        assert "Traceback" not in r.stderr, r.stderr
        if verdict == "rejected" or (verdict == "diverged" and cmd == "simulate"):
            assert r.returncode == 2 and r.stdout == "", r.stderr
            _rejected(r.stderr, "qnash: config error: ")
        else:
            assert r.returncode == 0, r.stderr
            out = json.loads(r.stdout)
            if cmd == "simulate":
                assert None not in out["x_final"] and out["theta_final"] is not None


@pytest.mark.slow
def test_a_diverging_emulation_stops_in_one_line_as_simulate_does(tmp_path):
    """The same config under `qnash up`: the player whose state is first non-finite stops
    with the line simulate prints (same round, same player), and so does the run; nothing
    non-finite goes on the wire."""
    doc = _with(base(dos="periodic"), "algorithm", delta=5.0)
    doc["run"]["rounds"] = 3000
    cfg = parse(toml(doc))
    k, i = _first_nonfinite(cfg, 3000)
    p = tmp_path / "d.toml"
    p.write_text(toml(doc))
    r = run_cli("up", p, "--out", tmp_path / "d.mcap", timeout=300)
    assert r.returncode == 2, r.stderr  # as simulate's: the player's bad input is up's
    assert "Traceback" not in r.stderr
    import re

    # the first to diverge (several may, in the same round: whichever stops first is named)
    said = re.findall(rf"qnash: round {k}: the state of player (\d+) is not "
                      r"finite", r.stderr)
    assert said, r.stderr
    assert re.search(rf"qnash up: player({'|'.join(said)}) exited with code 2; every process "
                     r"stopped", r.stderr), r.stderr


# -- a config's size: one limit (qnash.config.MAX_CONFIG) where a config is read and where a
# recording is: a config that runs is one whose recording every trace tool reads back

MIB = 1 << 20


def padded(tmp_path, size: int, name: str) -> "Path":  # noqa: F821
    """paper-nodos.toml grown to exactly `size` bytes by a comment (rounds: 300)."""
    text = (CONFIGS / "paper-nodos.toml").read_text().replace("rounds = 20000 ", "rounds = 300   ")
    head = "# " + "x" * (size - len(text.encode()) - 3) + "\n"
    p = tmp_path / name
    p.write_text(head + text)
    assert p.stat().st_size == size
    return p


@pytest.mark.slow
def test_a_config_over_1_mib_is_one_line_in_every_command(tmp_path):
    """Before, such a config ran and recorded, then every trace tool refused the file
    ("more than any config (at most 1 MiB): altered?")."""
    from tests.conftest import one_line_exit_2

    big = padded(tmp_path, MIB + 1, "big.toml")
    out = tmp_path / "big.mcap"
    for cmd in (["simulate", big], ["simulate", big, "--out", out], ["design", big],
                ["schedule", big], ["up", big, "--out", out],
                ["coordinator", big, "--connect", "tcp/127.0.0.1:9", "--out", out],
                ["sweep", big, "--grid", "algorithm.h=0.3,0.2", "--out", tmp_path / "r.csv"]):
        line = one_line_exit_2(run_cli(*cmd, timeout=120), str(big), "1,048,577 bytes",
                               "at most 1 MiB")
        assert line.startswith("qnash: config error: "), line
        assert not out.exists() and not (tmp_path / "r.csv").exists()
    one_line_exit_2(run_cli("simulate", big, "--set", "run.rounds=10"), "1,048,577 bytes")


def test_the_effective_config_of_overrides_is_held_to_the_same_limit():
    """With --set (or a sweep's point) what is served and recorded is the effective config:
    it is held to the limit too (in process: one argument of a command line is at most
    128 KiB here)."""
    from qnash.config import MAX_CONFIG
    from qnash.overrides import Override

    text = (CONFIGS / "paper-nodos.toml").read_text()
    many = [[0.5 + q, 0.25] for q in range(60000)]
    given = f"dos.intervals={many}"
    with pytest.raises(ConfigError, match=r"^x\.toml: [\d,]+ bytes of TOML with its --set "
                       r"overrides: a config is at most 1 MiB \(1,048,576 bytes\)$"):
        parse(text, "x.toml", ["dos.kind=intervals", Override(("dos", "intervals"), many, given)])
    few = many[:1000]
    cfg = parse(text, "x.toml", ["dos.kind=intervals",
                                 Override(("dos", "intervals"), few, f"dos.intervals={few}")])
    assert len(cfg.text.encode()) < MAX_CONFIG and len(cfg.schedule.intervals()) == 1000


@pytest.mark.slow
def test_a_config_just_under_1_mib_records_and_reads_back(tmp_path):
    from tests.emulation import verify

    cfg = padded(tmp_path, MIB, "just.toml")
    out = tmp_path / "just.mcap"
    p = run_cli("simulate", cfg, "--out", out, timeout=300)
    assert p.returncode == 0, p.stderr
    info = run_cli("info", out)
    assert info.returncode == 0 and info.stdout.splitlines()[0].endswith("(complete)"), info
    v = verify(out)
    assert v.returncode == 0 and v.stdout.startswith("verified 300 rounds"), v.stdout + v.stderr


@pytest.mark.slow
def test_a_million_dos_intervals_record_and_read_back(tmp_path):
    """A small config can make the most intervals a schedule may have (10^6, here random
    ones with full-precision floats): some 40 MB of qnash.dos metadata, which `info` and
    `replay --verify` read back."""
    from tests.emulation import verify

    text = (CONFIGS / "paper-nodos.toml").read_text().replace(
        'kind = "none"', 'kind = "random"\ntransitions = 1000000\nduration_s = 9000000000.0\n'
        'horizon_s = 10000000000.0\nseed = 7').replace("rounds = 20000 ", "rounds = 300   ")
    cfg = tmp_path / "many.toml"
    cfg.write_text(text)
    out = tmp_path / "many.mcap"
    p = run_cli("simulate", cfg, "--out", out, timeout=600)
    assert p.returncode == 0, p.stderr
    assert out.stat().st_size > 30e6  # the intervals are there
    info = run_cli("info", out, timeout=600)
    assert info.returncode == 0 and info.stdout.splitlines()[0].endswith("(complete)"), info
    v = verify(out)
    assert v.returncode == 0 and v.stdout.startswith("verified 300 rounds"), v.stdout + v.stderr
