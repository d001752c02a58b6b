"""The recording's layout: what a qnash MCAP file holds, for its writer and its readers.

coordinator/recorder.py writes it; traces/ reads it. Every bus message is a channel per key
with its exact wire bytes (msgpack, layouts in qnash/wire.py), but the players' states,
which are JSON (wire.state_record) so that any MCAP tool shows them; each channel's schema
(JSON Schema) documents its layout. Metadata records hold the config, the DoS intervals,
the summary (written last), and where repaired states begin.
"""

from __future__ import annotations

from . import wire

CONFIG = "qnash.config"  # toml, rounds, mode, run, Delta, seed; a python game: game_base, game_digest
DOS = "qnash.dos"  # intervals (JSON), kind
SUMMARY = "qnash.summary"  # json: the run's summary, written last
REPAIR = "qnash.repair"  # states asked for again at the end are recorded from this sequence on

_INT = {"type": "integer"}
_INTS = {"type": "array", "items": _INT}
SCHEMAS = {
    # msgpack channels: the schema documents the array layout of the wire bytes
    "tick": {"title": "tick [k]", "type": "array", "prefixItems": [_INT]},
    "tx": {"title": "tx [id, k, Q]", "type": "array", "prefixItems": [_INT, _INT, _INTS]},
    "rx": {"title": "rx [k, [[l, Q], ...] | null]", "type": "array",
           "prefixItems": [_INT, {"type": ["array", "null"]}]},
    "round": {"title": "round [k, decision: 0 delivered, 1 jammed, 2 incomplete]", "type": "array",
              "prefixItems": [_INT, _INT]},
    "state": {"title": "player state after round k", "type": "object",
              "properties": {"id": _INT, "k": _INT, "x": {"type": "number"},
                             "theta": {"type": "number"}, "successes": _INT,
                             "max_abs_q_x": _INT, "max_abs_q_y": _INT, "saturations": _INT,
                             "q_x_min": _INT, "q_x_max": _INT, "q_y_min": _INT, "q_y_max": _INT,
                             "saturations_delivered": _INT},
              "required": list(wire.STATE_FIELDS)},
    "drops": {"title": "dropped messages [[key, reason, count], ...]", "type": "array",
              "items": {"type": "array", "prefixItems": [{"type": "string"}, {"type": "string"}, _INT]}},
}
