import pytest

from tests.conftest import CONFIGS, one_line_exit_2, run_cli


def _fails(p, *needles, cmd="simulate"):
    r = run_cli(cmd, p)
    return one_line_exit_2(r, *needles)


def test_missing_key(write_config):
    _fails(write_config({"delta = 0.001": ""}), "[algorithm].delta", "missing")


@pytest.mark.slow
def test_wrong_type(write_config):
    _fails(write_config({"rounds = 20000": 'rounds = "many"'}), "[run].rounds", "integer")
    _fails(write_config({"p0 = 0.1": "p0 = [0.1]"}), "[game].p0", "number")


def test_unknown_key_is_not_ignored(write_config):
    _fails(write_config({"gamma1 = 0.9992": "gama1 = 0.9992\ngamma1 = 0.9992"}), "[algorithm].gama1",
           "unknown key")


def test_disconnected_graph(write_config):
    _fails(write_config({'kind = "ring"': 'kind = "edges"\nedges = [[1, 2], [3, 4], [4, 5]]'}),
           "[graph]", "disconnected")


def test_non_monotone_game(write_config):
    _fails(write_config({"p0 = 0.1": "p0 = -2.0"}), "[game]", "Assumption 2")


@pytest.mark.slow
def test_quadratic_game_must_be_monotone(write_config, tmp_path):
    text = (CONFIGS / "paper-nodos.toml").read_text()
    start, end = text.index("[game]"), text.index("[graph]")
    bad = text[:start] + '[game]\nkind = "quadratic"\nM = [[1.0, 3.0], [-3.0, -0.5]]\nb = [1.0, 1.0]\n\n' + text[end:]
    p = tmp_path / "q.toml"
    p.write_text(bad)
    _fails(p, "[game]", "not strongly monotone")
    good = bad.replace("[[1.0, 3.0], [-3.0, -0.5]]", "[[2.0, 0.5], [0.5, 2.0]]")
    p.write_text(good)
    assert run_cli("simulate", p, "--rounds", 100).returncode == 0


@pytest.mark.slow
def test_wrong_length_and_bad_toml(write_config, tmp_path):
    _fails(write_config({"xd = [5.0, 10.0, 15.0, 20.0, 25.0]": "xd = [5.0, 10.0]"}), "[game].xd",
           "expected 5 numbers")
    p = tmp_path / "broken.toml"
    p.write_text("[run\nDelta = ")
    _fails(p, "not valid TOML")
    _fails(tmp_path / "absent.toml", "absent.toml", "cannot read")


@pytest.mark.slow
@pytest.mark.parametrize("cmd", ["design", "schedule", "simulate"])
def test_bad_flag_is_one_line_exit_2(cmd):
    r = run_cli(cmd, CONFIGS / "paper.toml", "--bogus")
    assert r.returncode == 2 and "--bogus" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


FILES = {"non-UTF-8": (b"[game]\nkind = \"quadratic\xff\"\n", "invalid start byte at byte 24"),
         "MCAP": ((CONFIGS.parent / "tests/fixtures/v1-paper-nodos.mcap").read_bytes()[:4096],
                  "it looks like an MCAP recording: read it with `qnash info`"),
         "PNG": (b"\x89PNG\r\n\x1a\n" + bytes(range(256)), "it looks like a PNG image")}


@pytest.mark.parametrize("kind", FILES)
def test_a_config_that_is_no_text_names_what_it_is(tmp_path, kind):
    """A non-UTF-8 byte, or a recording or an image given as CONFIG: one line naming it, exit
    2, in every command that reads a config (before: a 42-line UnicodeDecodeError)."""
    data, why = FILES[kind]
    (cfg := tmp_path / "c.toml").write_bytes(data)
    for cmd in (["simulate"], ["design"], ["schedule"], ["up", "--out", tmp_path / "x.mcap"],
                ["coordinator", "--connect", "tcp/127.0.0.1:9"],
                ["sweep", "--grid", "algorithm.h=0.3,0.2", "--out", tmp_path / "r.csv"]):
        r = run_cli(cmd[0], cfg, *cmd[1:], timeout=60)
        one_line_exit_2(r, f"{cfg}: not a text file", why)


@pytest.mark.parametrize("args", [
    ["simulate", "--set", 'algorithm.quantizer="\xff"'],
    ["schedule", "--set", "algorithm.\xff=1"],
    ["sweep", "--grid", 'algorithm.quantizer="\xff",half', "--out", "{tmp}/r.csv"],
    ["sweep", "--grid", "algorithm.quantizer=\xff", "--plot", "{tmp}/p", "--out", "{tmp}/r.csv"]])
def test_an_argument_that_is_no_utf8_is_one_line(tmp_path, args):
    """A byte of no UTF-8 in --set or --grid (the shell passes it as is; Python keeps it as a
    lone surrogate): one line naming it, exit 2, before any run (was a 43-line
    UnicodeEncodeError where the effective config was encoded)."""
    import os

    argv = [os.fsdecode(a.replace("{tmp}", str(tmp_path)).encode("latin-1")) for a in args]
    r = run_cli(argv[0], CONFIGS / "paper.toml", "--rounds", 10, *argv[1:], timeout=60)
    one_line_exit_2(r, "not UTF-8 text")
    assert not (tmp_path / "r.csv").exists()


@pytest.mark.parametrize("set_, key, hint", [
    ("dos.eta=1e6", "[dos].eta", "eta < 1,000,000"),  # before: blamed tau_D
    ("dos.tau_D=0.0015", "[dos].tau_D", "tau_D >= 0.00151"),  # before: ">= 0.0015", met
    ("dos.tau_D=0.001", "[dos].tau_D", "allows up to 1,500,001 DoS intervals")])
def test_a_budget_over_the_interval_bound_names_the_key_and_a_hint_that_meets_it(set_, key, hint):
    r = run_cli("schedule", CONFIGS / "paper-budget.toml", "--set", set_)
    line = one_line_exit_2(r, key, hint, f"(from --set {set_})")
    if "tau_D >=" in hint:  # the hint's value is allowed
        v = hint.split(">= ")[1]
        assert run_cli("schedule", CONFIGS / "paper-budget.toml", "--set",
                       f"dos.tau_D={v}", "--json").returncode == 0, line
