"""[game] kind = "python": the user's gradient in the simulator, the reference and the player
processes (bit for bit alike), the shipped examples against an independent NE, the game
module's digest checked by every process, and a gradient that fails or is not monotone
refused in one line naming where."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize

from qnash import wire
from qnash.config import load
from qnash.errors import ConfigError
from qnash.memory import MemoryNet
from qnash.players.design import design
from qnash.players.game import GameError, PythonGame
from qnash.players.process import run_player
from qnash.simulator.inprocess import run_in_process
from qnash.simulator.simrecord import record
from qnash.simulator.simulate import simulate
from qnash.transport import GameMismatch
from tests.conftest import CONFIGS, ROOT, one_line_exit_2, run_cli
from tests.emulation import assert_same_result, assert_whole, start, stop, up, wait_for
from tests.test_reference import run as reference_run
from tests.test_simrecord import assert_same_payloads
from tests.test_terminal import assert_clean, at_terminal, ctrl_c_at_terminal, qnash


# -- independent costs f_i of the two shipped games, written from their docstrings ------------
def cournot_cost(i, x, a, b, e, c, d):
    S = float(np.sum(x))
    return c[i] * x[i] + d[i] * x[i] ** 2 / 2 - x[i] * (a - b * S - e * S ** 2)


def aggregative_cost(i, x, w, c, k):
    S = float(np.sum(x))
    return x[i] * (c + k * S) - w[i] * math.log(1 + x[i])


COSTS = {"cournot": cournot_cost, "aggregative": aggregative_cost}


def independent_ne(name: str, cfg) -> np.ndarray:
    """The NE by scipy: the first-order conditions df_i/dx_i = 0, each derivative a central
    difference of the cost f_i itself (not the module's gradient), solved by MINPACK's hybrd."""
    cost, params, n = COSTS[name], cfg.game.params, cfg.n

    def foc(x):
        out = np.empty(n)
        for i in range(n):
            h = 1e-5 * (1 + abs(x[i]))
            up_, down = x.copy(), x.copy()
            up_[i] += h
            down[i] -= h
            out[i] = (cost(i, up_, **params) - cost(i, down, **params)) / (2 * h)
        return out
    sol = scipy.optimize.root(foc, np.ones(n), method="hybr", tol=1e-12)
    assert np.abs(foc(sol.x)).max() < 1e-8, sol.message  # to the differences' precision
    # a Nash equilibrium: no player gains by moving alone (checked by scipy's scalar minimiser)
    for i in range(n):
        def alone(v, i=i):
            x = sol.x.copy()
            x[i] = v
            return cost(i, x, **params)
        best = scipy.optimize.minimize_scalar(alone, bounds=(sol.x[i] - 5, sol.x[i] + 5),
                                              method="bounded", options={"xatol": 1e-10})
        assert abs(best.x - sol.x[i]) < 1e-5, (name, i, best.x, sol.x[i])
    return sol.x


@pytest.mark.parametrize("name", ["cournot", "aggregative"])
def test_the_shipped_games_x_star_is_scipys_ne(name):
    cfg = load(CONFIGS / f"{name}.toml")
    assert isinstance(cfg.game, PythonGame)
    ne = independent_ne(name, cfg)
    assert np.abs(cfg.game.x_star - ne).max() < 1e-7, (cfg.game.x_star, ne)
    assert cfg.game.x_star_residual < 1e-10
    assert cfg.n == {"cournot": 5, "aggregative": 8}[name]


@pytest.mark.parametrize("name, jammed_share, error", [("cournot", 0.97, 0.05),
                                                        ("aggregative", 0.4, 1e-6)])
def test_the_shipped_games_converge_under_dos(name, jammed_share, error):
    """The quantized algorithm under the configs' DoS ends near scipy's NE, unsaturated."""
    cfg = load(CONFIGS / f"{name}.toml")
    r = simulate(cfg)
    assert cfg.jammed().mean() >= jammed_share
    x0_error = float(np.linalg.norm(cfg.game.x0 - cfg.game.x_star))
    assert x0_error > 5 and r["error_final"] < error, r["error_final"]
    assert np.abs(np.array(r["x_final"]) - independent_ne(name, cfg)).max() < error
    assert sum(r["saturations"]) == 0


@pytest.mark.parametrize("name, rounds, reading", [
    ("cournot", 6500, "action"), ("aggregative", 2000, "action"),
    ("cournot", 6500, "separate"), ("aggregative", 2000, "separate")])
def test_reference_is_players_for_a_python_game(name, rounds, reading):
    """players/reference.py, equation by equation, is Players bit for bit (with the batch
    function: cournot; the scalar one: aggregative), in both readings of y_ii (the gradient
    reads x_i and y_ij, never y_ii)."""
    cfg = load(CONFIGS / f"{name}.toml", sets=[f'algorithm.self_estimate="{reading}"'])
    mismatch, ref = reference_run(cfg, rounds)
    assert mismatch is None, f"the reference differs from Players after round {mismatch}"
    assert ref.successes >= 100 and np.abs(ref.x - cfg.game.x0).max() > 1.0


def test_one_player_rows_are_the_simulators_bits():
    """A player process holds one row: its gradient (a one-row batch) has the bits of the
    simulator's all-rows call, so a process and the simulator step alike."""
    cfg = load(CONFIGS / "cournot.toml")
    g = cfg.game
    Z = np.random.default_rng(3).uniform(0, 10, (5, 5))
    ids = np.arange(5)
    whole = g.gradients(ids, Z)
    assert all(g.gradients(ids[p:p + 1], Z[p:p + 1])[0] == whole[p] for p in range(5))


def test_a_whole_run_in_one_process_is_simulate(tmp_path):
    """Every role's loop on the in-memory bus (the players fetch the config and check the
    digest): simulate's result bit for bit, and a recording that verifies."""
    cfg = load(CONFIGS / "aggregative.toml")
    out = tmp_path / "run.mcap"
    res = run_in_process(cfg, 300, out, log=lambda m: None)
    assert_same_result(res, simulate(cfg, 300))
    assert_whole(out, 300)


def test_a_player_whose_module_differs_refuses(tmp_path):
    """The coordinator serves the module's digest; a player whose own differs, or which has
    none, refuses to start (exit code 2), and never runs code from the bus."""
    cfg = load(CONFIGS / "cournot.toml")
    origin = cfg.game.origin
    for game, why in [({**origin, "digest": "sha256:" + "0" * 64}, "differs from the coordinator's"),
                      ({**origin, "base": str(tmp_path)}, "not on this host")]:
        net = MemoryNet()
        c = net.bus()
        c.answer(wire.key("r", "config"), wire.run_info(cfg.text, 10, "lockstep", game))
        with pytest.raises(GameMismatch, match=why) as e:
            run_player(2, "r", wait_s=2.0, bus=net.bus())
        assert e.value.exit_code == 2 and str(e.value).startswith("player 2: ")
        assert len(str(e.value).splitlines()) == 1
    # an affine game's reply is byte for byte what it always was
    paper = load(CONFIGS / "paper-nodos.toml")
    assert wire.run_info(paper.text, 7, "lockstep") == wire.pack(
        {"toml": paper.text, "rounds": 7, "mode": "lockstep"})


FAILING = """
import math
import os

def gradient(i, z, mode="nan"):
    # player 3 fails while its action crosses (0.40, 0.41): at round 51, not near x* = 1
    if i == 2 and 0.40 < z[i] < 0.41:
        if mode == "raise":
            raise ValueError("boom")
        while mode == "loop":  # a game that never returns (its process stays up)
            pass
        return {"str": "1.5", "bool": True, "none": None}.get(mode, math.nan)
    return z[i] - 1.0

def not_monotone(i, z, mode=None):
    return math.sin(z[i]) + 0.1 * z[i]
"""

FAILING_TOML = """
[game]
kind = "python"
path = "g.py"
gradient = "gradient"
n = 4
params = { mode = "nan" }
[graph]
kind = "ring"
[algorithm]
h = 0.3
delta = 0.01
gamma1 = 0.995
theta0 = 1.0
R = 1000
[run]
Delta = 0.01
rounds = 200
"""


@pytest.fixture
def failing(tmp_path) -> Path:
    (tmp_path / "g.py").write_text(FAILING)
    (tmp_path / "bad.toml").write_text(FAILING_TOML)
    return tmp_path / "bad.toml"


@pytest.mark.parametrize("mode, what", [("nan", "returned nan at z = ["),
                                        ("raise", "raised ValueError: boom"),
                                        # numpy took these as 1.5, 1.0 and nan
                                        ("str", "returned str '1.5', not a float, at z = ["),
                                        ("bool", "returned bool True, not a float, at z = ["),
                                        ("none", "returned NoneType None, not a float")])
def test_a_failing_gradient_names_the_player_and_round(failing, tmp_path, mode, what):
    cfg = load(failing, [f"game.params.mode={mode}"])
    with pytest.raises(GameError, match="^round 51: the gradient of player 3 ") as e:
        simulate(cfg)
    assert what in str(e.value) and e.value.exit_code == 2
    if mode != "nan":
        return
    # the CLI: one line, exit 2; simulate --out leaves a file that is not taken as complete
    out = tmp_path / "x.mcap"
    r = run_cli("simulate", failing, "--set", f"game.params.mode={mode}", "--out", out)
    one_line_exit_2(r, "round 51: the gradient of player 3", what)
    info = run_cli("info", out)
    assert "complete)" not in info.stdout.splitlines()[0], info.stdout


def test_a_game_not_monotone_where_sampled_is_an_error_naming_the_point(failing):
    with pytest.raises(ConfigError, match=r"\[game\].gradient: the game is not strongly "
                                          r"monotone \(Assumption 2\) where sampled: at x = \[") as e:
        load(failing, ["game.gradient=not_monotone", "game.box=[0.0, 6.0]"])
    assert "lambda_min(sym dP/dx) = -" in str(e.value)
    # near x* alone it is monotone (cos > -0.1 there): the box is what finds the point
    load(failing, ["game.gradient=not_monotone"])


def test_design_reports_x_star_residual_and_warns_on_estimates():
    r = run_cli("design", CONFIGS / "cournot.toml", "--json")
    assert r.returncode == 0, r.stderr
    import json

    d = json.loads(r.stdout)
    assert d["x_star_residual"] < 1e-10
    assert any("mu = " in w and "not a guarantee" in w for w in d["warnings"])
    assert any(w.startswith("l = ") and "not a guarantee" in w for w in d["warnings"])
    assert 0.99 < d["rho_closed_loop"] < 0.9992  # linearised at x*: gamma1 = 0.9992 exceeds it
    cfg = load(CONFIGS / "cournot.toml", ["game.mu=2.0", "game.l=20.0"])
    given = design(cfg.game, cfg.graph, cfg.algo)
    assert given.mu == 2.0 and given.l == 20.0
    assert not any("not a guarantee" in w for w in given.warnings)


@pytest.mark.parametrize("set_, key, why", [
    ("game.gradient=nothing", "[game].gradient", "has no function 'nothing'"),
    ('game.path="nowhere.py"', "[game].path", "cannot read"),
    ("game.rho=[1.0, 2.0]", "[game].rho", "not used with kind = 'python'"),
    ("game.box=[1.0]", "[game].box", "expected [lo, hi]"),
])
def test_bad_python_game_keys_are_one_line(failing, set_, key, why):
    with pytest.raises(ConfigError) as e:
        load(failing, [set_])
    assert key in str(e.value) and why in str(e.value) and len(str(e.value).splitlines()) == 1


# -- real processes ------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("name, rounds", [("cournot", 3000), ("aggregative", 400)])
def test_up_lockstep_is_simulate_bit_for_bit(tmp_path, name, rounds):
    """Player processes each evaluating the user's gradient for their own row equal the
    simulator's all-rows evaluation bit for bit; the recording verifies and reports."""
    out, cfg = tmp_path / "run.mcap", load(CONFIGS / f"{name}.toml")
    res = up(CONFIGS / f"{name}.toml", rounds, out, "--lockstep")
    assert_same_result(res, simulate(cfg, rounds))
    record(cfg, rounds, tmp_path / "sim.mcap")  # every tx, rx, round and state: the same bytes
    assert_same_payloads(tmp_path / "sim.mcap", out)
    assert_whole(out, rounds)
    rep = run_cli("report", out, "--out", tmp_path / "report")
    assert rep.returncode == 0, rep.stderr
    assert (tmp_path / "report" / "fig4.png").exists()


@pytest.mark.slow
def test_a_player_with_another_module_refuses_at_a_terminal(tmp_path):
    """A coordinator started with one module; the module then changes on 'this host': the
    player typed at a terminal refuses in one line, exit code 2."""
    from qnash.up import free_port, listening

    games = tmp_path / "games"
    games.mkdir()
    (games / "cournot.py").write_text((ROOT / "games" / "cournot.py").read_text())
    toml = (CONFIGS / "cournot.toml").read_text().replace('"../games/cournot.py"',
                                                          '"games/cournot.py"')
    (tmp_path / "cournot.toml").write_text(toml)
    ep = f"tcp/127.0.0.1:{free_port()}"
    coord = start("coordinator", tmp_path / "cournot.toml", "--listen", ep, "--rounds", 10,
                  "--out", tmp_path / "run.mcap", "--wait", 30, stdout=subprocess.DEVNULL,
                  stderr=subprocess.DEVNULL)
    try:
        # the coordinator listens once it has loaded the config and its module (a fixed
        # sleep lost that race beside CPU hogs)
        port = int(ep.rsplit(":", 1)[1])
        wait_for(lambda: listening(port), 60, "the coordinator listening")
        (games / "cournot.py").write_text((games / "cournot.py").read_text() + "\n# edited\n")
        rc, screen = at_terminal(qnash("player", "--id", 1, "--connect", ep), timeout=60)
        assert_clean(rc, screen, want=2)
        lines = [ln for ln in str(screen).splitlines() if ln.strip()]
        assert len(lines) == 1 and "player 1: this host's game module" in lines[0], screen
        assert "differs from the coordinator's" in lines[0]
    finally:
        stop([coord])


def test_module_names_an_importable_module_with_the_same_digest(tmp_path):
    """module = "pkg.mod" is imported as Python imports it (here games/ is on sys.path's
    repository root); its digest is its file's, the same as path = that file's."""
    text = (CONFIGS / "cournot.toml").read_text().replace('path = "../games/cournot.py"',
                                                          'module = "games.cournot"')
    (tmp_path / "m.toml").write_text(text)
    by_module, by_path = load(tmp_path / "m.toml"), load(CONFIGS / "cournot.toml")
    assert by_module.game.digest == by_path.game.digest
    assert by_module.game.x_star.tolist() == by_path.game.x_star.tolist()
    (tmp_path / "none.toml").write_text(text.replace("games.cournot", "games.nowhere"))
    r = run_cli("simulate", tmp_path / "none.toml")
    one_line_exit_2(r, "[game].module: cannot import 'games.nowhere'")


def test_a_recording_refuses_another_module(failing, tmp_path):
    """The recording holds the module's digest: verify re-runs the recorded game only with
    that module, and says so in one line when it has changed."""
    out = tmp_path / "x.mcap"
    record(load(failing), 20, out)
    g = failing.parent / "g.py"
    g.write_text(g.read_text() + "\n# changed\n")
    r = run_cli("replay", out, "--verify")  # not verified: exit code 1, as for an altered config
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert "the game module here" in r.stderr and "is not the one recorded" in r.stderr


def test_design_of_a_non_monotone_game_at_a_terminal(failing):
    rc, screen = at_terminal(qnash("design", failing, "--set", "game.gradient=not_monotone",
                                   "--set", "game.box=[0.0, 6.0]"), timeout=60)
    assert_clean(rc, screen, want=2)
    lines = [ln for ln in str(screen).splitlines() if ln.strip()]
    assert len(lines) == 1 and "not strongly monotone" in lines[0] and "at x = [" in lines[0]


def test_monitor_and_replay_take_the_game_from_where_the_run_has_it(failing, tmp_path):
    """What a monitor gets from the config queryable (a coordinator's or a replay's) names
    the folder of the game's path: x* is found from any working directory."""
    from qnash.traces.monitor import View
    from qnash.traces.trace import Trace

    cfg = load(CONFIGS / "cournot.toml")
    toml, rounds, mode, game = wire.decode_run(
        wire.run_info(cfg.text, 10, "lockstep", cfg.game.origin))
    view = View("default")
    view.on_config(toml, rounds, mode, game)
    assert view.cfg is not None and view.cfg.game.x_star.tolist() == cfg.game.x_star.tolist()
    out = tmp_path / "x.mcap"
    record(load(failing), 5, out)
    assert Trace(out).game == load(failing).game.origin  # what a replay serves


def test_a_recording_made_elsewhere_finds_its_game_here_by_its_digest(tmp_path):
    """A recording from a container (base /app/configs) or another host names a folder that
    is not here: verify finds the same file under the current folder (./configs/../games/),
    runs it when its digest is the recorded one, and refuses it in one line when not. A
    config file of one's own gets no such search: its path is relative to itself."""
    import shutil

    there = tmp_path / "host1" / "app"
    (there / "configs").mkdir(parents=True)
    (there / "games").mkdir()
    shutil.copy(ROOT / "games" / "cournot.py", there / "games" / "cournot.py")
    shutil.copy(CONFIGS / "cournot.toml", there / "configs" / "cournot.toml")
    out = tmp_path / "x.mcap"
    record(load(there / "configs" / "cournot.toml"), 30, out)
    here = tmp_path / "host2" / "checkout"
    here.parent.mkdir()
    there.rename(here)  # the recorded folder is gone; the same files are under here
    r = run_cli("replay", out, "--verify", cwd=here)
    assert r.returncode == 0 and r.stdout.startswith("verified 30 rounds"), r.stdout + r.stderr
    r = run_cli("replay", out, "--verify", cwd=tmp_path)  # nothing of the kind here
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "cannot read" in r.stderr, r.stderr
    g = here / "games" / "cournot.py"
    g.write_text(g.read_text() + "\n# changed\n")
    r = run_cli("replay", out, "--verify", cwd=here)
    assert r.returncode == 1 and "is not the one recorded" in r.stderr, r.stderr
    (tmp_path / "games").mkdir()  # ./configs/../games/cournot.py exists, x/games/ does not
    (tmp_path / "configs").mkdir()
    shutil.copy(ROOT / "games" / "cournot.py", tmp_path / "games" / "cournot.py")
    (tmp_path / "x" / "configs").mkdir(parents=True)
    shutil.copy(CONFIGS / "cournot.toml", tmp_path / "x" / "configs" / "own.toml")
    one_line_exit_2(run_cli("design", tmp_path / "x" / "configs" / "own.toml", cwd=tmp_path),
                    "cannot read")


def test_compose_mounts_the_games_into_every_service():
    yaml = pytest.importorskip("yaml")
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    assert len(services) == 7
    for name, svc in services.items():
        assert "./games:/app/games:ro" in svc["volumes"], name
    assert load(CONFIGS / "cournot.toml").n == 5  # compose's five players run it as it is


@pytest.mark.slow
def test_up_stops_on_a_failing_gradient_naming_the_player_and_round(failing, tmp_path):
    """Player 3's gradient returns NaN at round 51: it stops with simulate's line (before its
    state goes on the wire), `qnash up` stops the run, and the recording is not complete."""
    out = tmp_path / "x.mcap"
    r = run_cli("up", failing, "--out", out, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr  # its player's code
    assert ("qnash: round 51: the gradient of player 3 (path g.py: gradient) returned nan"
            in r.stderr), r.stderr
    assert "player3 exited with code 2" in r.stderr
    info = run_cli("info", out)
    assert "complete)" not in info.stdout.splitlines()[0], info.stdout


@pytest.mark.slow
@pytest.mark.parametrize("secure", [(), ("--secure",)], ids=["open", "secure"])
def test_up_names_the_player_a_looping_game_holds_up(failing, tmp_path, secure):
    """Player 3's gradient loops for ever at round 51: every process stays up, so the
    coordinator's watchdog stops the run after 30 s without progress. It names the player
    the open round waits on, which the medium tells it (it said 'missing: nobody'); with
    --secure too, whose access control must let the medium say it."""
    out = tmp_path / "x.mcap"
    r = run_cli("up", failing, "--set", "game.params.mode='loop'", "--out", out, *secure,
                timeout=300)
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    assert ("no progress for 30 s after round 51; every process is here and round 52 waits "
            "on player/3 (its game may be in a loop)") in r.stderr, r.stderr
    info = run_cli("info", out)
    assert "complete)" not in info.stdout.splitlines()[0], info.stdout
    v = run_cli("replay", out, "--verify")  # what it holds is the run's, as far as it goes
    assert v.returncode == 0 and re.match(r"verified \d+ rounds of 200: the run was cut short",
                                          v.stdout), v.stdout


# -- a game whose code ends its process: a failed run, in one line, in every command ---------

ENDING = """
import os
import sys
import time


def gradient(i, z, how="none", marker=""):
    # player 3 ends its process while its action crosses (0.40, 0.41): at round 51
    if i == 2 and 0.40 < z[i] < 0.41:
        if how == "sys.exit":
            sys.exit(0)
        if how == "os._exit":
            os._exit(0)
        if how == "KeyboardInterrupt":
            raise KeyboardInterrupt
        if how == "libc._exit":  # beyond any trap: only who started the process can tell
            import ctypes
            ctypes.CDLL(None)._exit(0)
        if how == "SIGKILL":
            import signal
            os.kill(os.getpid(), signal.SIGKILL)
        if how == "sleep" and not os.path.exists(marker):  # slow, once: for a real Ctrl-C
            open(marker, "w").close()
            time.sleep(60)
    return z[i] - 1.0
"""

ENDINGS = {"sys.exit": "sys.exit(0)", "os._exit": "os._exit(0)",
           "KeyboardInterrupt": "KeyboardInterrupt"}


@pytest.fixture
def ending(tmp_path) -> Path:
    (tmp_path / "g.py").write_text(ENDING)
    (tmp_path / "bad.toml").write_text(FAILING_TOML.replace('params = { mode = "nan" }',
                                                            'params = { how = "none" }'))
    return tmp_path / "bad.toml"


def ended(how: str) -> tuple[str, str]:
    return ("round 51: the gradient of player 3 (path g.py: gradient) tried to end the "
            f"process ({ENDINGS[how]})", "a gradient must return a float")


@pytest.mark.parametrize("how", list(ENDINGS))
def test_simulate_of_a_game_that_ends_its_process_is_a_failed_run(ending, tmp_path, how):
    """Before: exit code 0 and nothing printed (sys.exit, os._exit), or "interrupted" (130)."""
    r = run_cli("simulate", ending, "--set", f"game.params.how={how!r}", "--json", timeout=120)
    one_line_exit_2(r, *ended(how))
    assert r.stdout == ""
    out = tmp_path / "x.mcap"
    r = run_cli("simulate", ending, "--set", f"game.params.how={how!r}", "--out", out,
                timeout=120)
    one_line_exit_2(r, *ended(how))
    info = run_cli("info", out)
    assert "cut short" in info.stdout.splitlines()[0], info.stdout
    # it holds round 51's messages: re-running it, the verifier meets the same end
    one_line_exit_2(run_cli("replay", out, "--verify"), *ended(how))


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("how", list(ENDINGS))
def test_a_sweep_stops_at_a_game_that_ends_its_process(ending, tmp_path, how, workers):
    """Before: --workers 1 exited 0 with a header-only CSV; --workers 2 hung (the pool waited
    for the worker that was gone)."""
    out = tmp_path / "rows.csv"
    r = run_cli("sweep", ending, "--grid", f"game.params.how=\"none\",{how!r}",
                "--workers", workers, "--out", out, timeout=120)
    line = one_line_exit_2(r, *ended(how))
    assert line.startswith("qnash sweep: round 51: "), line


@pytest.mark.slow
def test_a_sweep_whose_worker_dies_stops_in_one_line(ending, tmp_path):
    """A worker killed (here by its own game, beyond any trap): the sweep says so and exits
    1 at once, instead of waiting for the point forever."""
    out = tmp_path / "rows.csv"
    t0 = time.monotonic()
    r = run_cli("sweep", ending, "--grid", 'game.params.how="none","SIGKILL"', "--workers", 2,
                "--out", out, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "qnash sweep: a worker process ended (exit code -9) while it ran a point"), r.stderr
    assert time.monotonic() - t0 < 60


@pytest.mark.slow
@pytest.mark.parametrize("how", ["sys.exit", "os._exit"])
def test_up_of_a_game_that_ends_its_process_fails_at_once(ending, tmp_path, how):
    """Before: player 3 exited 0, `up` took no notice and its coordinator waited 60 s for
    the player. Now the player says what its game did (one line, exit 2), `up` stops the
    run at once with exit code 2, and the recording holds the rounds before, which verify."""
    out = tmp_path / "x.mcap"
    t0 = time.monotonic()
    r = run_cli("up", ending, "--set", f"game.params.how={how!r}", "--out", out, timeout=300)
    took = time.monotonic() - t0
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    said = [ln for ln in r.stderr.splitlines() if "tried to end the process" in ln]
    assert said == ["qnash: " + "; ".join(ended(how))], r.stderr
    assert r.stderr.strip().splitlines()[-1] == \
        "qnash up: player3 exited with code 2; every process stopped", r.stderr
    assert took < 45, f"{took:.0f} s: it waited for the player"
    info = run_cli("info", out)
    assert "complete)" not in info.stdout.splitlines()[0], info.stdout
    v = run_cli("replay", out, "--verify")
    assert v.returncode == 0 and "the run was cut short" in v.stdout, v.stdout + v.stderr


@pytest.mark.slow
def test_up_notices_a_player_that_exits_0_before_the_run_ends(ending, tmp_path):
    """A game that ends its process beyond any trap (libc's _exit): the player exits 0 in
    mid-run; `up` takes that for a failure within seconds instead of waiting for it."""
    out = tmp_path / "x.mcap"
    t0 = time.monotonic()
    r = run_cli("up", ending, "--set", 'game.params.how="libc._exit"', "--out", out,
                timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1] == (
        "qnash up: player3 exited with code 0 before the run ended (its python game's code "
        "ended it?); every process stopped"), r.stderr
    assert time.monotonic() - t0 < 45
    v = run_cli("replay", out, "--verify")
    assert v.returncode == 0 and "the run was cut short" in v.stdout, v.stdout + v.stderr


@pytest.mark.slow
def test_a_module_that_ends_its_process_on_import_is_one_line(tmp_path):
    """`sys.exit(0)` at the top of the module: refused as the config is read, in every
    command (before, simulate exited 0 printing nothing)."""
    (tmp_path / "g.py").write_text("import sys\nsys.exit(0)\n" + ENDING)
    cfg = tmp_path / "bad.toml"
    cfg.write_text(FAILING_TOML.replace('params = { mode = "nan" }', ""))
    for cmd in (["simulate"], ["design"], ["sweep", "--grid", "algorithm.h=0.3,0.2",
                                          "--workers", 2, "--out", tmp_path / "rows.csv"],
                ["up", "--out", tmp_path / "x.mcap"]):
        r = run_cli(cmd[0], cfg, *cmd[1:], timeout=120)
        one_line_exit_2(r, "[game].path: importing ", "g.py tried to end the process "
                        "(sys.exit(0))")
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.slow
def test_ctrl_c_in_a_slow_gradient_is_still_an_interrupt(ending, tmp_path):
    """A KeyboardInterrupt that a Ctrl-C raised inside the game's code is the user's, not
    the game's: simulate --out stops as interrupted (130) and its file verifies."""
    marker, out = tmp_path / "sleeping", tmp_path / "x.mcap"
    rc, text, after, _ = ctrl_c_at_terminal(
        qnash("simulate", ending, "--set", 'game.params.how="sleep"', "--set",
              f"game.params.marker={str(marker)!r}", "--out", out), marker.exists)
    assert rc == 130 and "tried to end" not in text, text
    assert after is not None and after < 10, text
    v = run_cli("replay", out, "--verify")
    assert v.returncode == 0 and v.stdout.startswith("verified 51 rounds of 200"), v.stdout


@pytest.mark.parametrize("source", ["device", "fifo", "huge", "folder"])
def test_a_game_source_that_is_no_regular_file_is_refused_unread(failing, tmp_path, source):
    """[game].path naming /dev/zero was read until the OOM killer struck (~24 GB), a FIFO
    waits for a writer forever: what is not a regular file is refused before it is opened,
    a file over 16 MiB after 16 MiB are read; one line, exit 2, in every command."""
    cfg = tmp_path / "bad.toml"
    if source == "device":
        path, why = "/dev/zero", "is not a regular file (a character device)"
    elif source == "fifo":
        os.mkfifo(path := str(tmp_path / "g.fifo"))
        why = "is not a regular file (a FIFO)"
    elif source == "folder":
        (tmp_path / "games").mkdir()
        path, why = str(tmp_path / "games"), "is not a regular file (a folder)"
    else:
        with open(path := str(tmp_path / "huge.py"), "wb") as f:
            f.truncate(17 << 20)  # sparse: no disk is spent on it
        why = "holds more than 16 MiB: not a game's source"
    cfg.write_text(FAILING_TOML.replace('path = "g.py"', f"path = {path!r}"))
    for cmd in (["simulate"], ["design"], ["sweep", "--grid", "algorithm.h=0.3,0.2",
                                          "--out", tmp_path / "rows.csv"],
                ["up", "--out", tmp_path / "x.mcap"]):
        r = run_cli(cmd[0], cfg, *cmd[1:], timeout=60)
        one_line_exit_2(r, "[game].path", why)
    assert not (tmp_path / "x.mcap").exists()


def test_a_batch_gradient_of_strings_is_refused(tmp_path):
    """gradient_batch returning strings or bools: refused as the config is read (numpy's
    astype(float) took ["1.5", ...] as numbers)."""
    (tmp_path / "g.py").write_text(FAILING + "\nimport numpy as np\n"
                                   "def batch(ids, Z, mode='nan'):\n"
                                   "    return np.array([str(z[i] - 1) for i, z in zip(ids, Z)])\n")
    (cfg := tmp_path / "bad.toml").write_text(FAILING_TOML.replace(
        'gradient = "gradient"', 'gradient = "gradient"\ngradient_batch = "batch"'))
    r = run_cli("simulate", cfg)
    one_line_exit_2(r, "gradient_batch (path g.py: gradient) returned an array of <U", "not a float")


def test_what_a_game_prints_goes_to_stderr(tmp_path):
    """A print in the game's module or gradient: on stderr, so that `simulate --json` and
    `design --json` still print one JSON object on stdout."""
    (tmp_path / "g.py").write_text(
        "print('loading the game')\n"
        "def gradient(i, z):\n    print('gradient', i)\n    return z[i] - 1.0\n")
    (cfg := tmp_path / "c.toml").write_text(FAILING_TOML.replace('params = { mode = "nan" }', ""))
    for cmd in ("simulate", "design"):
        r = run_cli(cmd, cfg, "--json")
        assert r.returncode == 0, r.stderr
        assert isinstance(json.loads(r.stdout), dict), r.stdout
        assert "loading the game" in r.stderr and "gradient 0" in r.stderr


def test_a_game_that_is_no_function_says_so_in_verify(tmp_path):
    """A gradient that reads a random number: `replay --verify` said "config altered"; the
    config and the digest match, so it says the game's output differs, and why."""
    (tmp_path / "g.py").write_text(
        "import random\n"
        "def gradient(i, z):\n    return z[i] - 1.0 + 1e-9 * random.random()\n")
    (cfg := tmp_path / "c.toml").write_text(FAILING_TOML.replace('params = { mode = "nan" }', ""))
    out = tmp_path / "x.mcap"
    r = run_cli("simulate", cfg, "--out", out)
    assert r.returncode == 0, r.stderr
    v = run_cli("replay", out, "--verify")
    assert v.returncode == 1 and "Traceback" not in v.stderr, v.stdout + v.stderr
    said = v.stdout + v.stderr
    assert "config altered" not in said, said
    assert "the game's output differs from the run's" in said, said
    assert "gave" in said and "a game must be a function of its arguments" in said, said
