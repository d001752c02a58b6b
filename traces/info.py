"""What `qnash info` says of a recording (info, made_by), and what a recording lacks
for a run to be read back (lacking: the final states of every player)."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from qnash import wire
from qnash.config import Config
from qnash.coordinator import summary as run_summary
from qnash.recording import FOXGLOVE, SUMMARY
from qnash.wire import topic_kind

from .records import Tell, TraceError
from .trace import Trace


def info(trace: Trace, progress: Tell | None = None) -> dict[str, Any]:
    """What is inside a recording: config, rounds, DoS share, players, channels, outcome;
    progress: the bytes read of the messages, when the summary does not say enough."""
    trace.check()
    cfg, table = trace.config, trace.config_table
    s = trace.summary or {}  # a finished run's summary saves reading the messages
    final_known = _numbers(s.get("x_final"), cfg.n) and all(
        k in s and (s[k] is None or _numbers(s[k])) for k in ("theta_final", "error_final"))
    # what the summary does not say is read off the messages, in one reading of the file
    need = (() if _counts(s.get("decisions")) else ("round",)) + (() if final_known
                                                                  else ("state",))
    datas = trace._datas_of(need, progress) if need else {}
    if "round" not in datas:
        decisions = s["decisions"]
    else:
        decisions = wire.tally(trace.decisions(datas["round"]))
    recorded = sum(decisions.values())
    jammed = cfg.jammed(trace.rounds)
    if final_known:
        x_final, theta, error = s["x_final"], s["theta_final"], s["error_final"]
    else:
        x_final, theta, error = _final(trace, cfg, datas["state"])
    return {
        "file": str(trace.path), "bytes": trace.path.stat().st_size,
        "complete": trace.complete, "finished": trace.summary is not None,
        "lacking": lacking(trace, cfg.n),
        "run": trace.run, "mode": trace.mode,
        "config": {"players": cfg.n, "game": table.get("game", {}).get("kind"),
                   "graph": table.get("graph", {}).get("kind"),
                   "dos": table.get("dos", {}).get("kind", "none"), "seed": cfg.dos.get("seed"),
                   "h": cfg.algo.h, "delta": cfg.algo.delta, "gamma1": cfg.algo.gamma1,
                   "theta0": cfg.algo.theta0, "R": cfg.algo.R, "quantizer": cfg.algo.quantizer,
                   "Delta": cfg.Delta},
        "rounds": trace.rounds, "recorded_rounds": recorded, "decisions": decisions,
        "dos_share": decisions["jammed"] / recorded if recorded else None,
        "schedule_dos_share": float(jammed.mean()),
        "players": list(range(1, cfg.n + 1)),
        "channels": trace.channel_list(),
        "messages": sum(trace.counts.values()),
        "x_final": x_final, "x_star": [float(v) for v in cfg.game.x_star],
        "theta_final": theta, "error_final": error,
        "duration_s": trace.duration_s,
        "start_ns": trace.start_ns, "end_ns": trace.end_ns,
        "chunks": len(trace.chunks) if trace.complete else None,
        "compression": sorted(c or "none" for c in trace.compressions),
        "made_by": made_by(trace),
    }


def made_by(trace: Trace) -> str | None:
    """What wrote the file: "export" (qnash export, a Foxglove view), "simulate" (simulate
    --out: one process, the in-memory medium), "emulation" (up or a coordinator: a run over
    Zenoh); None when nothing says (a killed writer's file has no summary)."""
    if FOXGLOVE in trace.metadata:
        return "export"
    s = trace.summary
    if s is None:
        return None
    return "simulate" if s.get("simulated") else "emulation"


def _counts(d: object) -> bool:
    """Whether a summary's decisions are a count of each kind, as the coordinator writes."""
    return (isinstance(d, dict) and d.keys() == set(wire.DECISIONS.values())
            and all(type(v) is int and v >= 0 for v in d.values()))


def _numbers(v: object, n: int | None = None) -> bool:
    """Whether v is a number (n None) or a list of n numbers, as the coordinator writes."""
    if n is None:
        return type(v) in (int, float)
    return isinstance(v, list) and len(v) == n and all(type(x) in (int, float) for x in v)


def lacking(trace: Trace, n: int) -> str | None:
    """What a finished recording lacks, in one line (None: nothing): what the run's summary
    says it lost, else what the message counts show (every round has one decision, and one
    rx and one state per player)."""
    from qnash.coordinator.summary import describe_lost

    s = trace.summary
    if s is None:
        return None  # cut short: said otherwise
    if s.get("lost"):
        try:
            return describe_lost(s["lost"])
        except (AttributeError, KeyError, TypeError) as e:
            raise TraceError(f"{trace.path}: {SUMMARY}'s lost is not what the coordinator writes "
                             f"({type(e).__name__}: {e})") from None
    rounds = trace.rounds
    per: dict[tuple[str, int | None], int] = {}
    for cid, c in trace.channels.items():
        kind, i = topic_kind(c.topic)
        if kind in ("round", "rx", "state"):
            per[kind, i] = per.get((kind, i), 0) + trace.counts.get(cid, 0)
    short: list[tuple[str, int | None, int]] = [(kind, None, per.get((kind, None), 0))
                                                for kind in ("round",)]
    short += [(kind, i, per.get((kind, i), 0)) for kind in ("rx", "state")
              for i in range(1, n + 1)]
    parts = [f"{rounds - c} {kind}{'s' if kind != 'rx' else ''}"
             + (f" of player {i}" if i else "") for kind, i, c in short if c < rounds]
    return "; ".join(parts) + " missing" if parts else None


# the id and k a state record starts with (wire.state_record); anything else is parsed whole
_STATE_HEAD = re.compile(rb'^\{"id": (\d+), "k": (\d+),', re.MULTILINE)
_STATE_HEAD_BYTES = 40  # ids and rounds of up to 10 digits each; longer: parsed whole


def _final(trace: Trace, cfg: Config, datas: list[bytes] | None = None
           ) -> tuple[list[float] | None, float | None, float | None]:
    """x, theta and ||x - x*|| after the last round every player reported (off the state
    messages' datas when given). Only that round's states are parsed; the others' ids and
    rounds are read off their records' first bytes (a file of a killed writer: every state
    is read, once)."""
    datas = trace._datas("state") if datas is None else datas
    # the first bytes of each record are enough for its id and k (the pattern is anchored
    # at each line, so only that much is searched: 65 MB of records are 17 MB of heads)
    joined = b"\n".join([d[:_STATE_HEAD_BYTES] for d in datas]) if datas else b""
    heads = _STATE_HEAD.findall(joined) if datas else []
    if len(heads) != len(datas) or joined.count(b"\n") != len(datas) - 1:
        return _final_each(datas, cfg)
    n = cfg.n
    ids = np.array([i for i, _ in heads]).astype(np.int64)
    ks = np.array([k for _, k in heads]).astype(np.int64)
    ok = (ids >= 1) & (ids <= n)
    pairs = np.unique(ks[ok] * (n + 1) + ids[ok])
    rounds, per = np.unique(pairs // (n + 1), return_counts=True)
    full = np.setdiff1d(rounds[per == n], ks[~ok])  # a stranger's id spoils its round
    if not len(full):
        return None, None, None
    last = int(full.max())
    return _final_each([datas[j] for j in np.flatnonzero(ks == last)], cfg)


def _final_each(datas: list[bytes], cfg: Config
                ) -> tuple[list[float] | None, float | None, float | None]:
    last: dict[int, dict[int, dict[str, Any]]] = {}
    for data in datas:
        try:
            st = wire.decode_state_record(data)
            last.setdefault(st["k"], {})[st["id"]] = st
        except (ValueError, KeyError, TypeError):
            continue  # `replay --verify` names a malformed message
    ids = set(range(1, cfg.n + 1))
    full = [k for k, by in last.items() if by.keys() == ids]
    if not full:
        return None, None, None
    by = last[max(full)]
    x = [by[i]["x"] for i in range(1, cfg.n + 1)]
    err = run_summary.error(x, cfg.game.x_star)  # the bits the coordinator's summary has
    return x, by[1]["theta"], err if math.isfinite(err) else None
