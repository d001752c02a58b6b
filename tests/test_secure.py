"""Access control (issue 6): --zenoh-config passes a user's own Zenoh config through, and
`--secure` / `qnash secure` make Zenoh itself enforce who may say what.

Real processes and real Zenoh sessions on loopback. The expected permissions are written
out here from the spec, not derived from qnash.secure, so a wrong policy fails."""

from __future__ import annotations

import json
import socket
import stat
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from qnash import wire
from tests.conftest import CONFIGS, ROOT, cli_json, run_cli
from tests.emulation import assert_same_result, simulate, start, stop, wait_for

NODOS = CONFIGS / "paper-nodos.toml"
N = 5

zenoh.init_log_from_env_or("error")


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def write_json5(path: Path, cfg: dict) -> Path:
    path.write_text(json.dumps(cfg))
    return path


def client_cfg(ep: str, user: str | None = None, password: str | None = None) -> zenoh.Config:
    c = {"mode": "client", "connect": {"endpoints": [ep]}, "scouting": {"multicast": {"enabled": False}}}
    if user:
        c["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
    return zenoh.Config.from_json5(json.dumps(c))


def session(path: Path) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(str(path)))


def try_session(path: Path) -> zenoh.Session | None:
    """A session from a file that may not be complete yet, to a router that may not be up."""
    try:
        return session(path)
    except (zenoh.ZError, OSError):
        return None


def start_router(*args) -> subprocess.Popen:
    """`qnash router ARGS`, once it says it listens."""
    p = start("router", *args, stderr=subprocess.PIPE, text=True)
    line = p.stderr.readline()
    assert "listening on" in line, line
    threading.Thread(target=p.stderr.read, daemon=True).start()  # never block the router
    return p


class Heard:
    """Everything a session receives under a key expression: (key, payload) pairs."""

    def __init__(self, s: zenoh.Session, keyexpr: str):
        self.samples: list[tuple[str, bytes]] = []
        self.sub = s.declare_subscriber(keyexpr, lambda x: self.samples.append(
            (str(x.key_expr), x.payload.to_bytes())))

    def keys(self) -> set[str]:
        return {k for k, _ in self.samples}


# -- --zenoh-config ------------------------------------------------------------------------

@pytest.mark.slow
def test_zenoh_config_endpoints_from_the_file_alone(tmp_path):
    """`qnash router --zenoh-config` listens where the file says (no --listen), and a client
    command reaches it through a file that alone names the endpoint (no --connect)."""
    ep, nobody = free_endpoint(), free_endpoint()
    router_file = write_json5(tmp_path / "router.json5", {"listen": {"endpoints": [ep]}})
    client_file = write_json5(tmp_path / "client.json5", {"mode": "client", "connect": {"endpoints": [ep]}})
    astray = write_json5(tmp_path / "astray.json5", {"mode": "client", "connect": {"endpoints": [nobody]}})
    router = start_router("--zenoh-config", router_file)
    try:
        with session(client_file) as a, session(client_file) as b:
            heard = Heard(b, "probe/**")
            time.sleep(0.3)
            a.put("probe/x", b"through the router of the file")
            wait_for(lambda: heard.samples, 10, "a put through the file's endpoint")
            heard.sub.undeclare()
        # a qnash client process: it opens its session (then finds no coordinator, exit 1)
        p = run_cli("player", "--id", "1", "--zenoh-config", client_file, "--wait", "2", timeout=60)
        assert p.returncode == 1 and "cannot open a Zenoh session" not in p.stderr, p.stderr
        assert "coordinator" in p.stderr, p.stderr
        # the control: the same command pointed at a port where no router listens
        p = run_cli("player", "--id", "1", "--zenoh-config", astray, "--wait", "1", timeout=60)
        assert p.returncode == 1 and "cannot open a Zenoh session" in p.stderr, p.stderr
    finally:
        stop([router])


@pytest.mark.parametrize("text, name, says", [
    ('{ mode: "client",\n  connect: { endpoints: [ 7 ', "syntax.json5", "line 2, column "),
    ('{ "nonsense_key": 3 }', "unknown.json5", "unknown field `nonsense_key`"),
    ('{ transport: { auth: { usrpwd: { usr: "x" } } } }', "nested.json5", "unknown field `usr`"),
    ('mode: client', "config.txt", "Unsupported file type"),
])
@pytest.mark.parametrize("cmd", ["router", "player", "monitor"])
def test_bad_zenoh_config_is_one_line_and_exit_2(tmp_path, text, name, says, cmd):
    bad = tmp_path / name
    bad.write_text(text)
    # a free port, so that a file wrongly accepted cannot touch anything else
    ep = free_endpoint()
    args = {"router": ["router", "--listen", ep],
            "player": ["player", "--id", "1", "--connect", ep, "--wait", "30"],
            "monitor": ["monitor", "--connect", ep, "--json", "--timeout", "5"]}[cmd]
    t0 = time.monotonic()
    p = run_cli(*args, "--zenoh-config", bad, timeout=60)
    assert p.returncode == 2, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert "--zenoh-config" in lines[0] and str(bad) in lines[0] and says in lines[0], lines[0]
    assert time.monotonic() - t0 < 15, "a bad file must not be retried for --wait seconds"


# -- qnash secure: the files -------------------------------------------------------------

def test_secure_writes_private_files_with_fresh_passwords(tmp_path):
    out = cli_json("secure", tmp_path / "a", "--config", NODOS, "--run", "r7",
                   "--connect", "tcp/coordinator:7447", "--listen", "tcp/0.0.0.0:7447",
                   "--router-dir", "/secure")
    d = tmp_path / "a"
    users = ["coordinator", "jammer"] + [f"player{i}" for i in range(1, N + 1)] + ["observer"]
    assert set(out["files"]) == {"router", "passwords", *users}
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for f in d.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    router = json.loads((d / "router.json5").read_text())
    assert router["mode"] == "router" and router["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert router["transport"]["auth"]["usrpwd"] == {"dictionary_file": "/secure/passwords.txt"}
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert sorted(s["id"] for s in acl["subjects"]) == sorted(users)
    assert all(k.startswith("qnash/r7/") for r in acl["rules"] for k in r["key_exprs"])
    lines = dict(line.split(":") for line in (d / "passwords.txt").read_text().splitlines())
    assert sorted(lines) == sorted(users)
    for u in users:
        c = json.loads((d / f"{u}.json5").read_text())
        assert c["mode"] == "client" and c["connect"]["endpoints"] == ["tcp/coordinator:7447"]
        assert c["transport"]["auth"]["usrpwd"] == {"user": u, "password": lines[u]}
        zenoh.Config.from_file(str(d / f"{u}.json5"))  # Zenoh loads every file
    zenoh.Config.from_file(str(d / "router.json5"))
    assert len(set(lines.values())) == len(users) and min(map(len, lines.values())) >= 24
    # fresh every time
    cli_json("secure", tmp_path / "b", "--config", NODOS)
    again = dict(line.split(":") for line in (tmp_path / "b" / "passwords.txt").read_text().splitlines())
    assert not set(again.values()) & set(lines.values())
    assert json.loads((tmp_path / "b" / "router.json5").read_text())["transport"]["auth"]["usrpwd"][
        "dictionary_file"] == str((tmp_path / "b" / "passwords.txt").resolve())


def test_compose_override_passes_each_service_its_own_file():
    yaml = pytest.importorskip("yaml")
    base = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    over = yaml.safe_load((ROOT / "docker-compose.secure.yml").read_text())["services"]
    assert set(over) == set(base)
    for name, svc in over.items():
        file = "router.json5" if name == "coordinator" else f"{name}.json5"
        # the base command, unchanged, plus its own file
        assert svc["command"] == f"{base[name]['command']} --zenoh-config /secure/{file}", name
        mounts = [v.rsplit(":", 2)[1] for v in svc["volumes"]]
        assert f"/secure/{file}" in mounts, name
        assert all(v.endswith(":ro") for v in svc["volumes"] if "/secure/" in v), name
        if name != "coordinator":
            assert not any("passwords" in v or "router" in v for v in svc["volumes"]), name
    assert "/secure/passwords.txt" in [v.rsplit(":", 2)[1] for v in over["coordinator"]["volumes"]]


def test_compose_publishes_the_router_on_loopback_only_and_has_no_version():
    yaml = pytest.importorskip("yaml")
    files = {f: yaml.safe_load((ROOT / f).read_text()) for f in ("docker-compose.yml",
                                                                  "docker-compose.secure.yml")}
    for f, doc in files.items():
        assert "version" not in doc, f  # obsolete in compose v2; 1.29 reads the file without it
    services = files["docker-compose.yml"]["services"]
    # `qnash monitor --connect tcp/localhost:7447` from the host, and from nowhere else
    assert services["coordinator"]["ports"] == ["127.0.0.1:${QNASH_HOST_PORT:-7447}:7447"]
    assert all("ports" not in svc for name, svc in services.items() if name != "coordinator")
    assert all("ports" not in svc for svc in files["docker-compose.secure.yml"]["services"].values())


# -- what Zenoh enforces: bare sessions against the generated router -------------------------

RUN = "acl"
KEYS = ["medium/tx/1", "medium/tx/2", "medium/tx/3", "medium/tick", "player/3/tick",
        "player/2/tick", "player/2/rx", "player/3/rx", "coordinator/round", "coordinator/wake",
        "coordinator/state/2", "coordinator/state/3", "coordinator/drops/player2",
        "coordinator/drops/jammer", "config", "coordinator/last", "elsewhere"]
# who may put what, from the spec
MAY_PUT = {
    "coordinator": {"medium/tick", "player/3/tick", "player/2/tick", "coordinator/wake"},
    "jammer": {"player/2/rx", "player/3/rx", "coordinator/round", "coordinator/drops/jammer"},
    "player2": {"medium/tx/2", "coordinator/state/2", "coordinator/drops/player2"},
    "player3": {"medium/tx/3", "coordinator/state/3"},
    "observer": set(),
}


@pytest.fixture
def acl_router(tmp_path):
    ep = free_endpoint()
    files = cli_json("secure", tmp_path / "sec", "--config", NODOS, "--run", RUN,
                     "--connect", ep, "--listen", ep)["files"]
    router = start_router("--zenoh-config", files["router"])  # listens where the file says
    yield ep, {k: Path(v) for k, v in files.items()}
    stop([router])


@pytest.mark.slow
def test_no_or_wrong_credentials_cannot_connect(acl_router):
    ep, files = acl_router
    password = json.loads(files["player2"].read_text())["transport"]["auth"]["usrpwd"]["password"]
    for who in [(), ("player2", password + "x"), ("mallory", password), ("player3", password)]:
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_cfg(ep, *who))
    # the same through qnash: a player without credentials never gets a session
    p = run_cli("player", "--id", "1", "--connect", ep, "--run", RUN, "--wait", "1", timeout=60)
    assert p.returncode == 1 and "cannot open a Zenoh session" in p.stderr, p.stderr
    # and the right ones work
    with zenoh.open(client_cfg(ep, "player2", password)):
        pass


@pytest.mark.slow
def test_each_user_publishes_only_its_own_keys(acl_router):
    ep, files = acl_router
    with session(files["observer"]) as obs, session(files["coordinator"]) as coord:
        heard, coord_heard = Heard(obs, f"qnash/{RUN}/**"), Heard(coord, f"qnash/{RUN}/**")
        sessions = {u: session(files[u]) for u in MAY_PUT if u not in ("observer", "coordinator")}
        sessions["coordinator"], sessions["observer"] = coord, obs
        time.sleep(0.5)
        for user, s in sessions.items():
            for k in KEYS:
                s.put(f"qnash/{RUN}/{k}", f"{user}|{k}".encode())
        expected = {f"{u}|{k}" for u, keys in MAY_PUT.items() for k in keys}
        wait_for(lambda: {p.decode() for _, p in heard.samples} >= expected, 10, "allowed puts")
        time.sleep(0.5)  # anything denied would have come by now
        got = {p.decode() for k, p in heard.samples if not p.startswith(b"observer|")}
        assert got == expected
        # the observer's own puts reached nobody (it hears them only in its own session)
        assert not any(p.startswith(b"observer|") for _, p in coord_heard.samples)
        heard.sub.undeclare()
        coord_heard.sub.undeclare()
        for u, s in sessions.items():
            if u not in ("observer", "coordinator"):
                s.close()


@pytest.mark.slow
def test_players_hear_only_their_own_keys(acl_router):
    _, files = acl_router
    with session(files["player2"]) as p2, session(files["player1"]) as p1, \
            session(files["jammer"]) as jam, session(files["coordinator"]) as coord:
        def send():
            p1.put(wire.tx_key(RUN, 1), b"tx1")
            jam.put(wire.rx_key(RUN, 3), b"rx3")
            jam.put(wire.rx_key(RUN, 2), b"rx2")
            coord.put(wire.key(RUN, "player", 2, "tick"), b"tick2")

        # more than player 2 may read: the router refuses the subscription as a whole
        snoop = Heard(p2, f"qnash/{RUN}/**")
        time.sleep(0.5)
        send()
        time.sleep(1.0)
        assert snoop.samples == []
        # its own keys: delivered (and, within its session, to the wide subscriber too)
        own = Heard(p2, wire.key(RUN, "player", 2, "*"))
        time.sleep(0.5)
        send()
        wait_for(lambda: len(own.samples) >= 2, 10, "player 2's own messages")
        time.sleep(0.5)
        assert sorted(p for _, p in own.samples) == [b"rx2", b"tick2"]
        assert sorted(p for _, p in snoop.samples) == [b"rx2", b"tick2"]
        snoop.sub.undeclare()
        own.sub.undeclare()


@pytest.mark.slow
def test_only_owners_declare_tokens_and_queryables(acl_router):
    _, files = acl_router
    with session(files["observer"]) as obs, session(files["player2"]) as p2, \
            session(files["player3"]) as p3, session(files["coordinator"]) as coord:
        alive: list[str] = []
        watch = obs.liveliness().declare_subscriber(
            wire.key(RUN, "alive", "**"), lambda s: alive.append(str(s.key_expr)), history=True)
        forged = [p2.liveliness().declare_token(wire.key(RUN, "alive", r))
                  for r in ("player/3", "jammer", "coordinator")]
        own = p2.liveliness().declare_token(wire.key(RUN, "alive", "player", 2))
        fake = [p2.declare_queryable(k, lambda q: q.reply(str(q.key_expr), b"forged"))
                for k in (wire.key(RUN, "config"), wire.history_key(RUN, 3), wire.last_key(RUN))]
        wait_for(lambda: alive, 10, "player 2's own token")
        time.sleep(0.5)
        assert alive == [wire.key(RUN, "alive", "player", 2)]
        assert [str(r.ok.key_expr) for r in obs.liveliness().get(wire.key(RUN, "alive", "**"),
                                                                 timeout=2) if r.ok] == alive
        for k in (wire.key(RUN, "config"), wire.history_key(RUN, 3), wire.last_key(RUN)):
            assert [r for r in p3.get(k, timeout=1) if r.ok] == [], k  # nobody answers
        # the coordinator's token and queryables do work
        token = coord.liveliness().declare_token(wire.key(RUN, "alive", "coordinator"))
        real = [coord.declare_queryable(wire.key(RUN, "config"), lambda q: q.reply(str(q.key_expr), b"cfg")),
                coord.declare_queryable(wire.key(RUN, "coordinator", "**"),
                                        lambda q: q.reply(str(q.key_expr), b"coord"))]
        wait_for(lambda: len(alive) == 2, 10, "the coordinator's token")
        time.sleep(0.3)
        # every reply, not one per key (the default keeps one: for player 2, its own or the
        # coordinator's, whichever comes first, so either may be the one kept)
        for asker, want in ((obs, [b"cfg"]), (p3, [b"cfg"]),
                            (p2, [b"cfg", b"forged"])):  # its own answers it in its session
            got = asker.get(wire.key(RUN, "config"), timeout=2,
                            consolidation=zenoh.ConsolidationMode.NONE)
            assert sorted(r.ok.payload.to_bytes() for r in got if r.ok) == want
        # a player's history is its own: player 3 gets it, player 2 and the observer do not
        assert [r.ok.payload.to_bytes() for r in p3.get(wire.history_key(RUN, 3), timeout=2)
                if r.ok] == [b"coord"]
        # (player 2's own forged queryable answers it inside its session: not the router's)
        for name, asker in (("observer", obs), ("player 2", p2)):
            assert b"coord" not in [r.ok.payload.to_bytes() for r in
                                    asker.get(wire.history_key(RUN, 3), timeout=1) if r.ok], name
        assert [r for r in p3.get(wire.last_key(RUN), timeout=1) if r.ok] == []  # the jammer's
        # nobody may ask anything else of it
        assert [r for r in p3.get(wire.key(RUN, "coordinator", "wake"), timeout=1) if r.ok] == []
        for x in (watch, *forged, own, *fake, token, *real):
            x.undeclare()


# -- real runs ---------------------------------------------------------------------------

@pytest.mark.slow
def test_up_secure_equals_simulate_and_leaves_nothing_behind(tmp_path):
    import os

    rounds, tmp = 500, tmp_path / "tmp"
    tmp.mkdir()
    p = run_cli("up", NODOS, "--rounds", rounds, "--secure", "--out", tmp_path / "run.mcap",
                "--json", timeout=900, env={**os.environ, "TMPDIR": str(tmp)})
    assert p.returncode == 0, p.stderr
    line = next(ln for ln in p.stderr.splitlines() if "--secure" in ln)
    assert "held in memory only" in line, line
    assert list(tmp.iterdir()) == [], "left behind"
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert_same_result(res, simulate(NODOS, rounds))
    assert set(res["exit_codes"].values()) == {0}


@pytest.mark.slow
def test_up_secure_stops_an_impostor_with_player_2s_credentials(tmp_path):
    """While a run goes, a session logged in as player 2 forges player 3's integers, the
    medium's delivery to player 3 and the coordinator's stop ticks. Zenoh drops them all:
    the observer (and so the jammer and the players) never gets them, and the run ends
    exactly as simulate."""
    rounds, sec = 4000, tmp_path / "sec"
    up_err = open(tmp_path / "up.err", "w+")
    up = start("up", NODOS, "--rounds", rounds, "--secure", "--secure-dir", sec,
               "--out", tmp_path / "run.mcap", "--json", stdout=subprocess.PIPE,
               stderr=up_err, text=True)
    obs, mon = None, None
    try:
        obs = wait_for(lambda: try_session(sec / "observer.json5"), 60, "the router of the run")
        ep = json.loads((sec / "player2.json5").read_text())["connect"]["endpoints"][0]
        heard = Heard(obs, "qnash/default/**")
        # the observer's credentials also serve `qnash monitor`
        mon = start("monitor", "--zenoh-config", sec / "observer.json5", "--json", "--for", "0.3",
                    "--timeout", "60", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_for(lambda: wire.tx_key("default", 3) in heard.keys() or up.poll() is not None,
                 120, "player 3 to play")
        assert up.poll() is None, "the run ended before the impostor came"

        with pytest.raises(zenoh.ZError):  # no credentials: no session at all
            zenoh.open(client_cfg(ep))
        forged = {
            wire.tx_key("default", 3): wire.tx(3, 10**6, [0] * N),
            wire.rx_key("default", 3): wire.rx(10**6, None),
            wire.key("default", "medium", "tick"): wire.tick(wire.STOP),
            wire.key("default", "player", 3, "tick"): wire.tick(wire.STOP),
            wire.round_key("default"): b"forged round",
            wire.state_key("default", 3): b"forged state",
        }
        with zenoh.open(zenoh.Config.from_file(str(sec / "player2.json5"))) as impostor:
            token = impostor.liveliness().declare_token(wire.key("default", "alive", "player", 3))
            for _ in range(3):
                for k, data in forged.items():
                    impostor.put(k, data)
                time.sleep(0.2)
            n_before = len(heard.samples)
            wait_for(lambda: len(heard.samples) > n_before + 50 or up.poll() is not None, 30,
                     "the run to go on")
            token.undeclare()
        assert up.poll() is None, "the run ended: did a forged stop get through?"
        snapshot = list(heard.samples)
        assert any(k == wire.tx_key("default", 3) for k, _ in snapshot[n_before:]), \
            "the observer hears player 3's real messages"
        leaked = [(k, d) for k, d in snapshot if forged.get(k) == d]
        assert leaked == [], leaked

        heard.sub.undeclare()
        obs.close()
        obs = None

        snap, mon_err = mon.communicate(timeout=120)
        assert mon.returncode == 0, mon_err
        assert len(snap.strip().splitlines()) == 1 and json.loads(snap), snap
        out, _ = up.communicate(timeout=900)
    finally:
        if obs is not None:
            obs.close()
        stop([p for p in (mon, up) if p is not None])
        up_err.seek(0)
        err = up_err.read()
        up_err.close()
    assert up.returncode == 0, err[-3000:]
    res = json.loads(out.strip().splitlines()[-1])
    assert_same_result(res, simulate(NODOS, rounds))
    assert set(res["exit_codes"].values()) == {0}
    assert not res.get("dropped"), res.get("dropped")  # nothing forged reached anyone
    assert res["decisions"] == {"delivered": rounds, "jammed": 0, "incomplete": 0}


@pytest.mark.slow
@pytest.mark.parametrize("topology", ["router", "coordinator-is-router"])
def test_hand_started_secure_deployment_equals_simulate(tmp_path, topology):
    """`qnash secure`'s files, each process given only its own file (endpoints from the
    files too): a separate router, or the coordinator as the router (as in compose)."""
    rounds, run, ep = 300, "hand", free_endpoint()
    files = cli_json("secure", tmp_path / "sec", "--config", NODOS, "--run", run,
                     "--connect", ep, "--listen", ep)["files"]
    procs = []
    try:
        if topology == "router":
            procs.append(start_router("--zenoh-config", files["router"]))
            coord_file = files["coordinator"]
        else:
            coord_file = files["router"]
        coord = start("coordinator", NODOS, "--run", run, "--rounds", rounds, "--zenoh-config",
                      coord_file, "--out", tmp_path / "run.mcap", "--json",
                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs.append(coord)
        procs.append(start("jammer", "--run", run, "--zenoh-config", files["jammer"]))
        procs += [start("player", "--id", i, "--run", run, "--zenoh-config", files[f"player{i}"])
                  for i in range(1, N + 1)]
        out, _ = coord.communicate(timeout=600)
        assert coord.returncode == 0
        for p in procs[-N - 1:]:
            assert p.wait(30) == 0
    finally:
        stop(procs)
    assert_same_result(json.loads(out.strip().splitlines()[-1]), simulate(NODOS, rounds))


@pytest.mark.slow
def test_a_wrong_password_is_said_at_once_as_such_in_one_line(acl_router, tmp_path):
    """Not retried for the whole --wait and reported as a connection failure: exit 2."""
    _, files = acl_router
    cfg = json.loads(files["player2"].read_text())
    cfg["transport"]["auth"]["usrpwd"]["password"] += "x"
    bad = tmp_path / "bad.json5"
    bad.write_text(json.dumps(cfg))
    t0 = time.monotonic()
    p = run_cli("player", "--id", 2, "--run", RUN, "--zenoh-config", bad, "--wait", 30,
                timeout=60)
    assert p.returncode == 2, p.stderr
    assert time.monotonic() - t0 < 15  # at once, not after --wait
    assert p.stderr.strip().splitlines() == [
        f"qnash: the router at {cfg['connect']['endpoints'][0]} refused the session: wrong or "
        "unknown user/password in the --zenoh-config file"]


@pytest.mark.slow
def test_listening_beyond_loopback_without_access_control_warns(tmp_path):
    port = free_endpoint().rsplit(":", 1)[1]
    p = start("router", "--listen", f"tcp/0.0.0.0:{port}", stderr=subprocess.PIPE)
    try:
        wait_for(lambda: socket.socket().connect_ex(("127.0.0.1", int(port))) == 0, 30,
                 "the router")
    finally:
        stop([p])
    err = p.stderr.read().decode()
    assert (f"qnash: warning: listening on tcp/0.0.0.0:{port} without access control" in err), err
    # on loopback, or with the access-control file of `qnash secure`, no warning
    files = cli_json("secure", tmp_path / "sec", "--config", NODOS, "--listen",
                     f"tcp/0.0.0.0:{port}")["files"]
    for args in (["--listen", f"tcp/127.0.0.1:{port}"], ["--zenoh-config", files["router"]]):
        q = start("router", *args, stderr=subprocess.PIPE)
        try:
            wait_for(lambda: socket.socket().connect_ex(("127.0.0.1", int(port))) == 0, 30,
                     "the router")
        finally:
            stop([q])
        assert "warning" not in q.stderr.read().decode(), args


@pytest.mark.slow
def test_qnash_up_secure_keeps_no_secret_on_disk_even_when_killed(tmp_path):
    """The credentials live in memory files that die with the run: nothing in the
    temporary directory while it runs, nothing after `up` is SIGKILLed."""
    import os
    import re
    import signal

    from tests.emulation import alive

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    log = tmp_path / "up.log"
    p = start("up", NODOS, "--secure", "--rounds", 10**6, "--out", tmp_path / "s.mcap",
              stdout=subprocess.DEVNULL, stderr=open(log, "wb"),
              env={**os.environ, "TMPDIR": str(tmp)})
    m = wait_for(lambda: re.search(r"pids: (.*)", log.read_text()), 60, "the pids")
    pids = [int(x) for x in re.findall(r"\b(\d+)\b", m[1])]
    wait_for(lambda: (tmp_path / "s.mcap").exists() and (tmp_path / "s.mcap").stat().st_size
             > 20000, 60, "the run to be going")
    leftovers = [q for q in tmp.rglob("*") if "secure" in q.name or q.name == "passwords.txt"]
    assert leftovers == [], leftovers
    assert "held in memory only" in log.read_text()
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    try:
        wait_for(lambda: not any(alive(q) for q in pids), 30, "every child of up to exit")
    except AssertionError:
        left = {q: open(f"/proc/{q}/cmdline").read().replace("\0", " ")[:120]
                for q in pids if alive(q)}
        raise AssertionError(f"still running after up was killed: {left}") from None
    assert [q for q in tmp.rglob("*") if "secure" in q.name or "password" in q.name] == []


@pytest.mark.parametrize("where", ["/proc/x", "FILE"])
def test_secure_dir_that_cannot_be_written_is_bad_input(tmp_path, where):
    """--secure-dir names a directory of the user's: one we cannot write in is bad input
    (one line, exit code 2) before anything starts, not a failed run (1)."""
    if where == "FILE":
        where = tmp_path / "a-file"
        where.write_text("x")
    out = tmp_path / "run.mcap"
    r = run_cli("up", NODOS, "--rounds", 10, "--secure", "--secure-dir", where, "--out", out,
                timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--secure-dir" in lines[0] and str(where) in lines[0], r.stderr
    assert not out.exists()
