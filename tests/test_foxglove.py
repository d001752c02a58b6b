"""`qnash monitor --foxglove` against a running `qnash up`: a WebSocket client speaking
Foxglove's protocol (serverInfo, advertise, subscribe, binary message frames) gets each
player's state, tx integers and the DoS decision per round, stamped t = k Delta, and they are
the recording's values.

The protocol is foxglove.websocket.v1; foxglove-sdk's server names it foxglove.sdk.v1 (the
same protocol under its new name, and the only one it accepts), so the client offers both, as
Foxglove does."""

from __future__ import annotations

import asyncio
import json
import signal
import struct
import subprocess
import time

import pytest

from qnash.up import free_port, listening
from tests.conftest import CONFIGS, ROOT, run_cli
from tests.emulation import QNASH, verify, wait_for
from tests.test_export import read_all
from tests.test_trace_monitor import router_endpoint

websockets = pytest.importorskip("websockets")

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # binary opcode: u32 subscription id, u64 log time (ns), payload


async def listen(url: str, want: set[str], until: float) -> tuple[dict, dict, list]:
    """(serverInfo, {topic: advertised channel}, [(topic, log time ns, payload)]): subscribe
    to every advertised channel whose topic ends with one of `want`, read until `until`."""
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None,
                                  open_timeout=30) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        info, channels, by_sub, got = None, {}, {}, []
        while time.monotonic() < until:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, until - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, str):
                m = json.loads(frame)
                if m["op"] == "serverInfo":
                    info = m
                elif m["op"] == "advertise":
                    subs = []
                    for c in m["channels"]:
                        channels[c["topic"]] = c
                        if any(c["topic"].endswith(w) for w in want):
                            by_sub[c["id"]] = c["topic"]
                            subs.append({"id": c["id"], "channelId": c["id"]})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif frame[0] == MESSAGE_DATA:
                sub, t = struct.unpack_from("<IQ", frame, 1)
                got.append((by_sub[sub], t, bytes(frame[13:])))
        return info, channels, got


@pytest.mark.slow
def test_foxglove_serves_the_run_as_recorded(tmp_path):
    out, rounds = tmp_path / "up.mcap", 4000
    up = subprocess.Popen([*QNASH, "up", CONFIGS / "paper.toml", "--rounds", str(rounds),
                           "--out", out], cwd=ROOT, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    port = free_port()
    mon = None
    try:
        ep = wait_for(lambda: router_endpoint(up.pid), 60, "the router of qnash up")
        mon = subprocess.Popen([*QNASH, "monitor", "--foxglove", "--port", str(port),
                                "--connect", ep], cwd=ROOT, stderr=subprocess.PIPE, text=True)
        want = {"/state/1", "/state/4", "/tx/2", "/coordinator/round", "/dos", "/convergence"}
        url = f"ws://127.0.0.1:{port}"
        wait_for(lambda: listening(port), 30, "the Foxglove server")
        info, channels, got = asyncio.run(listen(url, want, time.monotonic() + 8))
        assert up.wait(300) == 0
    finally:  # nothing left running, whatever failed
        try:
            if up.poll() is None:
                up.send_signal(signal.SIGINT)
                try:
                    up.wait(60)
                except subprocess.TimeoutExpired:
                    up.kill()  # its children die with it (up's _die_with)
                    raise
        finally:
            if mon is not None:
                mon.send_signal(signal.SIGINT)
                try:
                    err = mon.communicate(timeout=30)[1]
                except subprocess.TimeoutExpired:
                    mon.kill()
                    raise
    assert mon.returncode == 130, err  # Ctrl-C: 130, wherever the interrupt lands
    assert "Traceback" not in err and f"at ws://127.0.0.1:{port}" in err, err
    assert "time stamps are t = k*Delta" in err, err
    assert info is not None and info["name"] == "qnash default"
    for c in channels.values():
        assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
        assert json.loads(c["schema"])["$schema"].endswith("/draft/2020-12/schema")
    assert verify(out).returncode == 0
    _, recorded = read_all(out)
    rec_state = {(topic, json.loads(data)["k"]): data for topic, enc, _, _, _, data in recorded
                 if "/state/" in topic}
    rec_tx = {(topic, v[1]): v[2] for topic, _, _, _, v, _ in recorded if "/tx/" in topic}
    rec_round = {v[0]: v[1] for topic, _, _, _, v, _ in recorded if topic.endswith("/round")}
    ns = 10_000_000  # Delta = 0.01 s
    seen: dict[str, int] = {}
    for topic, t, payload in got:
        v = json.loads(payload)
        seen[topic.rsplit("/", 1)[-1] if "/state/" not in topic else "state"] = \
            seen.get(topic.rsplit("/", 1)[-1] if "/state/" not in topic else "state", 0) + 1
        if "/state/" in topic:
            assert payload == rec_state[topic, v["k"]]  # the recorder's bytes exactly
            assert t == (v["k"] + 1) * ns
        elif "/tx/" in topic:
            assert v["Q"] == rec_tx[topic, v["k"]] and v["Q_x"] == v["Q"][1]
            assert t == v["k"] * ns
        elif topic.endswith("/round"):
            assert v["decision"] == rec_round[v["k"]] and t == v["k"] * ns
        elif topic.endswith("/dos"):
            assert v["dos"] == int(rec_round[v["k"]] == 1) and t == v["k"] * ns
        else:
            assert t == v["k"] * ns and v["error"] >= 0 and len(v["x"]) == 5
    assert seen.get("state", 0) > 100 and seen.get("dos", 0) > 100 and seen.get("2", 0) > 0, seen
    assert seen.get("round", 0) > 100 and seen.get("convergence", 0) > 10, seen


def test_monitor_foxglove_flags_are_checked():
    p = run_cli("monitor", "--foxglove", "--json")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip() == "qnash monitor: --foxglove serves until Ctrl-C; drop --json"


def test_garbage_clients_make_one_line_each_not_a_flood():
    """Two clients sending 1,000 garbage frames each: one stderr line per client (before:
    a line per frame, 150,880 in 40 s), and after `every` seconds one line with the count."""
    import foxglove

    from qnash.traces.foxglove import OncePerClient, quiet_sdk_log

    lines: list[str] = []
    quiet_sdk_log(lines.append)
    ctx = foxglove.Context()
    server = foxglove.start_server(name="t", host="127.0.0.1", port=0, context=ctx)

    async def garbage():
        async with websockets.connect(f"ws://127.0.0.1:{server.port}", close_timeout=0.2,
                                      subprotocols=SUBPROTOCOLS) as ws:
            for i in range(500):
                await ws.send("garbage{" + str(i))
                await ws.send(b"\x99\x00garbage")
            await asyncio.sleep(0.3)
    try:
        asyncio.run(garbage())
        asyncio.run(garbage())
    finally:
        server.stop()
    assert len(lines) == 2 and all("Invalid message from 127.0.0.1:" in s for s in lines), lines
    # the rate limit, on a clock of its own
    now = [0.0]
    said: list[str] = []
    h = OncePerClient(said.append, every=10, clock=lambda: now[0])
    log = __import__("logging").getLogger("t")
    for t in range(25):
        now[0] = t
        h.emit(log.makeRecord("t", 40, "", 0, "Error sending message to 10.0.0.1:5: slow", (),
                              None))
    assert said == ["qnash monitor: foxglove: Error sending message to 10.0.0.1:5: slow"] + [
        "qnash monitor: foxglove: Error sending message to 10.0.0.1:5: slow (9 more like it "
        "in 10 s)"] * 2
