"""The trace commands' help and their answers to bad input: one line, exit code 2."""

import pytest

from tests.conftest import ROOT, run_cli
from tests.trace_recordings import recording


@pytest.fixture(scope="module")
def realtime(tmp_path_factory):
    return recording("realtime", tmp_path_factory.getbasetemp())[0]


@pytest.mark.parametrize("cmd, words", [
    ("info", ["channels", "--json"]),
    ("cat", ["--topic", "KEYEXPR", "--json", "mcap cat", "ros2 topic echo", "**/rx",
             "<N bytes>", "!undecoded", "log_time_ns", "cut short", "exit code 1"]),
    ("replay", ["--verify", "--rate", "--loop", "--start-offset", "--topics", "--connect",
                "bit for bit", "ros2 bag play"]),
    ("report", ["--out", "fig1", "fig4.csv", "report.md", "unquantized", "--format",
                "png|pdf|svg", "--dpi", "--no-title"]),
    ("export", ["--foxglove", "OUT.mcap", "json", "k*Delta", "dos", "foxglove-layout.json",
                "--force"]),
    ("recover", ["-o", "no footer", "last flush"]),
    ("monitor", ["--connect", "--run", "--once", "--json", "saturations", "rounds/s",
                 "--foxglove", "--port", "k*Delta"]),
])
def test_help_explains(cmd, words):
    p = run_cli(cmd, "--help")
    assert p.returncode == 0
    text = " ".join(p.stdout.split())
    for w in words:
        assert w in text, (cmd, w)


def one_line_exit_2(*args, says: str):
    p = run_cli(*args, timeout=60)
    assert p.returncode == 2, (args, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], (args, p.stderr)


@pytest.mark.parametrize("cmd", [["info"], ["replay", "--verify"],
                                 pytest.param(["report", "--out", "x"], marks=pytest.mark.slow),
                                 ["recover", "-o", "x.mcap"]])
def test_a_file_that_is_not_an_mcap(cmd, tmp_path):
    one_line_exit_2(cmd[0], ROOT / "README.md", *cmd[1:], says="README.md: not an MCAP file")
    one_line_exit_2(cmd[0], tmp_path / "nothing.mcap", *cmd[1:], says="does not exist")


@pytest.mark.slow
def test_an_mcap_that_is_not_a_qnash_recording(tmp_path):
    from mcap.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    one_line_exit_2("info", other, says="no qnash.config metadata")
    one_line_exit_2("report", other, "--out", tmp_path / "r", says="no qnash.config metadata")
    p = run_cli("replay", other, "--verify")
    assert p.returncode == 1 and "not verified: the recording has no config" in p.stderr


@pytest.mark.slow
@pytest.mark.parametrize("flags, says", [
    (["--rate", "0"], "--rate must be > 0"),
    (["--rate", "-2"], "--rate must be > 0"),
    (["--start-offset", "-1"], "--start-offset must be >= 0"),
    (["--topics", "a//b"], "--topics 'a//b': not a Zenoh key expression"),
    (["--topics", "elsewhere/**"], "--topics 'elsewhere/**': matches none of the"),
    (["--verify", "--loop"], "--verify publishes nothing; drop --loop"),
    (["--verify", "--topics", "**"], "--verify publishes nothing; drop --topics"),
    (["--rate", "fast"], "Invalid value for '--rate'"),
])
def test_replay_bad_flags(realtime, flags, says):
    one_line_exit_2("replay", realtime, *flags, says=says)


@pytest.mark.slow
def test_recover_will_not_overwrite_its_input(realtime):
    one_line_exit_2("recover", realtime, "-o", realtime, says="would overwrite the recording")


@pytest.mark.parametrize("flags, says", [(["--for", "-1"], "--for"),
                                         (["--timeout", "x"], "--timeout"),
                                         (["--connect"], "--connect")])
def test_monitor_bad_flags(flags, says):
    one_line_exit_2("monitor", *flags, says=says)


@pytest.mark.slow
def test_a_damaged_chunk_in_a_finished_file(realtime, tmp_path):
    from mcap.reader import make_reader

    with open(realtime, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(realtime.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(data)
    one_line_exit_2("report", bad, "--out", tmp_path / "r", says="damaged at byte")
    p = run_cli("replay", bad, "--verify")
    assert p.returncode == 1 and "not verified: the recording is damaged" in p.stderr
