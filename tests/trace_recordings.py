"""Real recordings for the tests of info/replay/report/recover/monitor, each made once.

Every recording is a real `qnash up` run (router, coordinator, jammer and 5 players over
Zenoh) written to a real MCAP file; the first test that asks for one pays for it.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jsonschema
import jsonschema.validators
import msgpack
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from qnash.wire import topic_kind
from tests.conftest import CONFIGS, cli_json

RUNS = {  # name: config, rounds, mode.  Kept short: lockstep runs some 200-400 rounds/s here.
    "paper": ("paper.toml", 2000, "--lockstep"),  # 98 % DoS: both delivered and jammed rounds
    "nodos": ("paper-nodos.toml", 1500, "--lockstep"),
    "realtime": ("paper-nodos.toml", 200, "--realtime"),  # 2 s of wall clock
}


@functools.cache
def recording(name: str, base: Path) -> tuple[Path, dict]:
    """(MCAP path, the `up --json` summary) of RUNS[name], recorded under base."""
    config, rounds, mode = RUNS[name]
    out = base / f"{name}.mcap"
    res = cli_json("up", CONFIGS / config, "--rounds", rounds, "--out", out, mode, timeout=300)
    return out, res


def messages(path: Path):
    """(topic, kind, player, log_time, data) in recorded order, by the official stream
    reader: of a torn file (killed writer), everything before the tear."""
    with open(path, "rb") as f:
        try:
            for _, channel, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                yield (channel.topic, *topic_kind(channel.topic), m.log_time, m.data)
        except McapError:
            return


def round_of(kind: str, data: bytes) -> int:
    if kind == "state":
        return json.loads(data)["k"]
    m = msgpack.unpackb(data)
    return m[1] if kind == "tx" else m[0]


def official_reader_check(path: Path, n: int) -> int:
    """Open with the official mcap reader: tick, round, and tx/rx/state channels of players
    1..n listed; every message decodes (msgpack), every state as JSON valid against its
    jsonschema. Returns the number of state messages divided by n."""
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        kinds = {}
        for c in summary.channels.values():
            kind, i = topic_kind(c.topic)
            kinds.setdefault(kind, set()).add(i)
        assert kinds["tx"] == kinds["rx"] == kinds["state"] == set(range(1, n + 1)), kinds
        assert kinds["round"] == {None} and "tick" in kinds
        states, validators = 0, {}
        for schema, channel, m in r.iter_messages():
            assert schema.encoding == "jsonschema"
            if channel.message_encoding == "json":
                if schema.id not in validators:
                    s = json.loads(schema.data)
                    # the draft it declares (2020-12: prefixItems), not a guessed default
                    assert s.get("$schema") == "https://json-schema.org/draft/2020-12/schema"
                    cls = jsonschema.validators.validator_for(s, default=None)
                    cls.check_schema(s)
                    validators[schema.id] = cls(s, format_checker=cls.FORMAT_CHECKER)
                validators[schema.id].validate(json.loads(m.data))
                states += 1
            else:
                assert channel.message_encoding == "msgpack"
                msgpack.unpackb(m.data)
    return states // n
