"""`--set SECTION.KEY=VALUE` on every command that takes a CONFIG (issue 13, "Overrides").

An override acts as the same edit of the file would, is validated as the file's keys are
(bad input: one line naming it, exit code 2), and the effective config is what runs, is
served to the players and is recorded (Config.text: tomli_w's TOML, only when there are
overrides; without, the file's text byte for byte)."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from qnash.cli import main
from qnash.config import Config, load, parse
from qnash.errors import ConfigError
from qnash.overrides import Override, apply, parse_set
from tests.conftest import CONFIGS, cli_json, one_line_exit_2, run_cli

NODOS = CONFIGS / "paper-nodos.toml"
PAPER = CONFIGS / "paper.toml"
COMMANDS = ("design", "schedule", "simulate", "up", "coordinator")
ROUNDS = 300


def _same(a: Config, b: Config) -> None:
    """Two configs that run alike: every field Config has (numpy's arrays compared as such)."""
    for x, y in ((a.game.M, b.game.M), (a.game.b, b.game.b), (a.game.x0, b.game.x0),
                 (a.graph.A, b.graph.A)):
        assert x.shape == y.shape and np.array_equal(x, y)
    assert (a.algo, a.Delta, a.rounds, a.dos) == (b.algo, b.Delta, b.rounds, b.dos)
    assert a.schedule.intervals() == b.schedule.intervals()


def _cli(capsys, *args) -> tuple[int, str, str]:
    """qnash ARGS in this process (fast): (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return e.value.code or 0, out, err


def _summary(capsys, *args) -> dict:
    rc, out, err = _cli(capsys, *args, "--json")
    assert rc == 0, err
    res = json.loads(out)
    for k in ("wall_s", "rounds_per_s"):  # the only figures of a run that are not its config's
        res.pop(k)
    return res


# -- one --set string -----------------------------------------------------------------------

@pytest.mark.parametrize("given, path, value", [
    ("algorithm.R=1", ("algorithm", "R"), 1),
    ("algorithm.h=0.4", ("algorithm", "h"), 0.4),
    ('algorithm.quantizer="half"', ("algorithm", "quantizer"), "half"),
    ("algorithm.quantizer='half'", ("algorithm", "quantizer"), "half"),
    ("dos.intervals=[[0,5]]", ("dos", "intervals"), [[0, 5]]),
    ("dos.intervals = [[0, 5], [10.5, 2]]", ("dos", "intervals"), [[0, 5], [10.5, 2]]),
    ("dos.kind=periodic", ("dos", "kind"), "periodic"),  # a bare word: a string
    ("game.x0=[1, 2, 3, 4, 5]", ("game", "x0"), [1, 2, 3, 4, 5]),
    ("dos.seed=7", ("dos", "seed"), 7),
    ("dos.seed=0x7e7", ("dos", "seed"), 2023),
    ("run.rounds=1_000", ("run", "rounds"), 1000),
    ("algorithm.R=true", ("algorithm", "R"), True),  # TOML: refused later, as an integer
    ("a.b.c=x", ("a", "b", "c"), "x"),  # deeper keys: the config says whether they exist
])
def test_parse_set(given, path, value):
    o = parse_set(given)
    assert o == Override(path, value, given)
    assert type(o.value) is type(value)
    assert o.key == ".".join(path)


@pytest.mark.parametrize("given, needle", [
    ("algorithm.R", "no '='"),
    ("=1", "empty key"),
    ("  =1", "empty key"),
    ("algorithm=1", "expected SECTION.KEY"),
    ("algorithm.=1", "expected SECTION.KEY"),
    (".R=1", "expected SECTION.KEY"),
    ("algorithm..R=1", "expected SECTION.KEY"),
    ("algorithm.R=", "no value"),
    ("dos.intervals=[[0,5]", "not a TOML value"),
    ("dos.kind=random walk", "not a TOML value"),
    ('algorithm.quantizer="half', "not a TOML value"),
    ("algorithm.R=1\nalgorithm.h = 2", "one TOML value"),
])
def test_parse_set_refuses(given, needle):
    with pytest.raises(ConfigError) as e:
        parse_set(given)
    msg = str(e.value)
    assert needle in msg and msg.startswith("--set ") and "\n" not in msg, msg


# -- the effective config -------------------------------------------------------------------

def test_without_overrides_the_text_is_the_file():
    for p in (NODOS, PAPER):
        assert load(p).text == load(p, []).text == p.read_text()


@pytest.mark.parametrize("base, sets, edit", [
    (NODOS, ["algorithm.R=7"], {"R = 262143": "R = 7"}),
    (NODOS, ["algorithm.h=0.4", "algorithm.h=0.3"], {"h = 0.44": "h = 0.3"}),  # the last wins
    (NODOS, ['algorithm.quantizer="half"'], {'quantizer = "uniform"': 'quantizer = "half"'}),
    (NODOS, ["dos.kind=intervals", "dos.intervals=[[0, 0.5], [1, 0.25]]"],
     {'kind = "none"': 'kind = "intervals"\nintervals = [[0, 0.5], [1, 0.25]]'}),
    (NODOS, ["game.x0=[1.0, 2, 3, 4, 5]"], {"x0 = [0.0, 0.0, 0.0, 0.0, 0.0]":
                                             "x0 = [1.0, 2, 3, 4, 5]"}),
    (NODOS, ["graph.kind=edges", "graph.edges=[[1, 2], [2, 3], [3, 4], [4, 5]]"],
     {'kind = "ring"': 'kind = "edges"\nedges = [[1, 2], [2, 3], [3, 4], [4, 5]]'}),
    (PAPER, ["dos.seed=7"], {"seed = 2023": "seed = 7"}),
    (PAPER, ["run.Delta=0.02", "run.rounds=500"], {"Delta = 0.01": "Delta = 0.02",
                                                   "rounds = 150000": "rounds = 500"}),
])
def test_override_is_the_edit_and_its_text_reparses(write_config, base, sets, edit):
    cfg = load(base, sets)
    edited = write_config(edit, base=base.name)
    _same(cfg, load(edited))
    assert tomllib.loads(cfg.text) == tomllib.loads(edited.read_text())
    again = parse(cfg.text, "the effective text")  # what players and `replay` parse
    _same(cfg, again)
    assert again.text == cfg.text
    first = cfg.text.splitlines()[0]  # where it came from, for whoever reads the recording
    assert first.startswith(f"# {base}") and all(f"--set {s}" in first or f"'{s}'" in first
                                                  for s in sets), first


def test_dos_seed():
    """The recorder stores cfg.dos["seed"] (and the summary's seed): the overridden one."""
    base, cfg = load(PAPER), load(PAPER, ["dos.seed=7"])
    assert (base.dos["seed"], cfg.dos["seed"]) == (2023, 7)
    assert base.schedule.intervals() != cfg.schedule.intervals()
    for bad, needle in (("dos.seed=-1", "must be >= 0"), ("dos.seed=1.5", "expected an integer"),
                        (f"dos.seed={2**63}", "must be <="), ("dos.seed=seven", "expected an integer")):
        with pytest.raises(ConfigError, match=r"\[dos\]\.seed: .*" + needle):
            load(PAPER, [bad])
    with pytest.raises(ConfigError, match=r"\[dos\]\.seed: not used with kind = 'none' "
                                          r"\(from --set dos.seed=7\)"):
        load(NODOS, ["dos.seed=7"])


def test_apply_leaves_the_document_alone():
    raw = tomllib.loads(NODOS.read_text())
    before = json.dumps(raw)
    out = apply(raw, [parse_set("algorithm.R=1"), parse_set("dos.kind=periodic")])
    assert json.dumps(raw) == before
    assert out["algorithm"]["R"] == 1 and out["dos"]["kind"] == "periodic"
    assert apply({}, [parse_set("run.rounds=5")]) == {"run": {"rounds": 5}}  # a table is made
    with pytest.raises(ConfigError, match=r"\[algorithm\]\.h is not a table"):
        apply(raw, [parse_set("algorithm.h.x=1")])


# -- the command line -----------------------------------------------------------------------

@pytest.mark.parametrize("sets, edit", [
    (["algorithm.R=1"], {"R = 262143": "R = 1"}),
    (["algorithm.R=3", "algorithm.h=0.3"], {"R = 262143": "R = 3", "h = 0.44": "h = 0.3"}),
    (["dos.kind=periodic", "dos.period_s=0.5", "dos.on_s=0.2"],
     {'kind = "none"': 'kind = "periodic"\nperiod_s = 0.5\non_s = 0.2'}),
])
def test_simulate_with_set_is_the_edited_file(capsys, write_config, sets, edit):
    flags = [a for s in sets for a in ("--set", s)]
    got = _summary(capsys, "simulate", NODOS, "--rounds", ROUNDS, *flags)
    assert got == _summary(capsys, "simulate", write_config(edit), "--rounds", ROUNDS)
    assert got != _summary(capsys, "simulate", NODOS, "--rounds", ROUNDS)


def test_simulate_with_set_as_a_process(capsys, write_config):
    """The same through a real process (one, to stay fast): the summary of the file edited."""
    got = cli_json("simulate", NODOS, "--rounds", ROUNDS, "--set", "algorithm.R=2")
    got.pop("wall_s"), got.pop("rounds_per_s")
    assert got == _summary(capsys, "simulate", write_config({"R = 262143": "R = 2"}),
                           "--rounds", ROUNDS)


def test_schedule_and_design_take_set(capsys):
    rc, out, err = _cli(capsys, "schedule", PAPER, "--json", "--set", "dos.seed=7")
    assert rc == 0, err
    assert json.loads(out)["seed"] == 7
    rc, out, err = _cli(capsys, "design", NODOS, "--json", "--set", "algorithm.R=5")
    assert rc == 0, err
    assert json.loads(out)["R"] == 5


@pytest.mark.parametrize("cmd", COMMANDS)
def test_help_explains_set(capsys, cmd):
    rc, out, _ = _cli(capsys, cmd, "--help")
    assert rc == 0
    assert "--set SECTION.KEY=VALUE" in out and "TOML" in out, out


def _fails(cmd, *args, needles=(), config=NODOS):
    r = run_cli(cmd, config, *args)
    return one_line_exit_2(r, *needles)


@pytest.mark.parametrize("cmd, given, needles", [
    ("simulate", "algorithm.R", ("--set", "algorithm.R", "no '='")),
    ("design", "=1", ("--set", "empty key")),
    ("schedule", "algorithm.gama1=1", ("[algorithm].gama1", "unknown key",
                                       "from --set algorithm.gama1=1")),
    ("simulate", "algoritm.R=1", ("unknown section [algoritm]", "from --set algoritm.R=1")),
    ("simulate", "algorithm.R=abc", ("[algorithm].R", "expected an integer", "from --set")),
    ("up", "game.x0=[1, 2]", ("[game].x0", "expected 5 numbers", "from --set")),  # a shape
    ("coordinator", "dos.intervals=[[0,5]", ("--set", "not a TOML value")),
    ("simulate", "algorithm.h.x=1", ("[algorithm].h is not a table", "--set algorithm.h.x=1")),
    ("up", "algorithm.h=nan", ("[algorithm].h", "finite", "from --set algorithm.h=nan")),
])
def test_bad_set_is_one_line_exit_2(tmp_path, cmd, given, needles):
    extra = ["--out", tmp_path / "x.mcap"] if cmd in ("up", "coordinator") else []
    _fails(cmd, "--set", given, *extra, needles=needles)
    assert not (tmp_path / "x.mcap").exists()  # refused before anything ran


def test_bad_set_at_a_terminal():
    from tests.test_terminal import assert_clean, at_terminal, qnash

    rc, text = at_terminal(qnash("simulate", NODOS, "--set", "algorithm.R=0"), 60)
    assert_clean(rc, text, want=2)
    assert text.lines == [text.lines[0]] and "[algorithm].R: must be >= 1" in text.lines[0] \
        and "(from --set algorithm.R=0)" in text.lines[0], text


def test_up_passes_the_overrides_to_its_coordinator(tmp_path):
    from qnash.up import Up

    u = Up(NODOS, 5, "lockstep", 50, tmp_path / "x.mcap", "default",
           sets=["algorithm.h=0.4", "dos.kind=periodic"])
    try:
        argv = u.argv["coordinator"]
        assert argv[argv.index("coordinator") + 1] == str(NODOS)
        assert [a for a in argv if a.startswith("--set")] == [
            "--set=algorithm.h=0.4", "--set=dos.kind=periodic"]
        assert not any("--set" in a for name, v in u.argv.items() if name != "coordinator"
                       for a in v)
    finally:
        u.cleanup()


# -- end to end: the effective config is recorded -------------------------------------------

@pytest.mark.slow
def test_up_records_the_effective_config(tmp_path):
    from qnash.simulator.simulate import simulate
    from qnash.traces.trace import Trace
    from tests.emulation import verify

    out = tmp_path / "x.mcap"
    res = cli_json("up", NODOS, "--rounds", 50, "--set", "algorithm.h=0.4", "--out", out)
    assert res["successful_rounds"] == 50 and set(res["exit_codes"].values()) == {0}
    want = load(NODOS, ["algorithm.h=0.4"])
    trace = Trace(out)
    assert trace.config_text == want.text  # the coordinator's, from the same --set
    assert tomllib.loads(trace.config_text)["algorithm"]["h"] == 0.4
    assert trace.config.algo.h == 0.4
    assert cli_json("info", out)["config"]["h"] == 0.4
    # the players ran it: lockstep == simulate bit for bit, of the effective config
    assert res["x_final"] == simulate(want, 50)["x_final"] != simulate(load(NODOS), 50)["x_final"]
    p = verify(out)
    assert p.returncode == 0 and p.stdout.startswith("verified 50 rounds"), p.stdout + p.stderr



QUADRATIC = """
[game]
kind = "quadratic"
M = [[2.0, 0.0], [0.0, 2.0]]
b = [1.0, 1.0]
"""


@pytest.mark.parametrize("bad", ["game.M=[[1.0, 0.0], [0.0, 1.0]]", "game.b=[1.0, 2.0]",
                                 "game.mu=1.0", "game.p0=0.5"])
def test_a_game_key_of_another_kind_is_named_not_ignored(bad):
    """Each [game] kind takes its own keys (config.GAME_KEYS): hvac once ignored M and b."""
    key = bad.split("=")[0].split(".")[1]
    if key == "p0":
        with pytest.raises(ConfigError, match=r"\[game\]\.p0: not used with kind = 'quadratic' "
                                              r"\(from --set game.p0=0.5\)"):
            parse(QUADRATIC, sets=[bad])
        return
    with pytest.raises(ConfigError, match=rf"\[game\]\.{key}: not used with kind = 'hvac'"):
        load(PAPER, [bad])
