"""The recording's layout: what a qnash MCAP file holds, for its writer and its readers.

coordinator/recorder.py writes it; traces/ reads it. Every bus message is a channel per key
with its exact wire bytes (msgpack, layouts in qnash/wire.py), but the players' states,
which are JSON (wire.state_record, with t = (k + 1) Delta) so that any MCAP tool shows them;
each channel's schema (JSON Schema, declaring its draft: DRAFT) documents its layout.
Metadata records hold the config, the DoS intervals, the summary (written last), and where
repaired states begin. `qnash export --foxglove` (traces/export.py) makes a json-only view.
"""

from __future__ import annotations

from typing import Any

from . import wire

CONFIG = "qnash.config"  # toml, rounds, mode, run, Delta, seed; a python game: game_base, game_digest
DOS = "qnash.dos"  # intervals (JSON), kind
SUMMARY = "qnash.summary"  # json: the run's summary, written last
REPAIR = "qnash.repair"  # states asked for again at the end are recorded from this sequence on
FOXGLOVE = "qnash.foxglove"  # an export's (qnash export): how its time axis was made

DRAFT = "https://json-schema.org/draft/2020-12/schema"  # what every schema declares
_INT = {"type": "integer"}
_INTS = {"type": "array", "items": _INT}


def _tuple(*items: dict[str, Any]) -> dict[str, Any]:
    """An array of exactly these items (so strict validators, Ajv's strictTuples, accept it)."""
    return {"type": "array", "prefixItems": list(items), "minItems": len(items), "items": False}


_LAYOUTS = {
    # msgpack channels: the schema documents the array layout of the wire bytes
    "tick": {"title": "tick [k]", **_tuple(_INT)},
    "tx": {"title": "tx [id, k, Q]", **_tuple(_INT, _INT, _INTS)},
    "rx": {"title": "rx [k, [[l, Q], ...] | null]",
           **_tuple(_INT, {"anyOf": [{"type": "array", "items": _tuple(_INT, _INTS)},
                                     {"type": "null"}]})},
    "round": {"title": "round [k, decision: 0 delivered, 1 jammed, 2 incomplete]",
              **_tuple(_INT, {"enum": [0, 1, 2]})},
    "state": {"title": "player state after round k (t = (k + 1) Delta: x(k+1) holds from then)",
              "type": "object",
              "properties": {"id": _INT, "k": _INT, "t": {"type": "number"},
                             "x": {"type": "number"},
                             "theta": {"type": "number"}, "successes": _INT,
                             "max_abs_q_x": _INT, "max_abs_q_y": _INT, "saturations": _INT,
                             "q_x_min": _INT, "q_x_max": _INT, "q_y_min": _INT, "q_y_max": _INT,
                             "saturations_delivered": _INT},
              "required": [*wire.STATE_FIELDS, "t"]},
    "drops": {"title": "dropped messages [[key, reason, count], ...]", "type": "array",
              "items": _tuple({"type": "string"}, {"type": "string"}, _INT)},
}
SCHEMAS = {kind: {"$schema": DRAFT, **s} for kind, s in _LAYOUTS.items()}
