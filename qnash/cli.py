"""The `qnash` command line."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from . import output
from .config import Config, ConfigError, load

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="Quantized distributed Nash equilibrium seeking under DoS attacks: design, "
    "simulate and emulate the algorithm of Feng, Ye, Xie and Xu.",
)

ConfigArg = Annotated[Path, typer.Argument(help="Run config (TOML), e.g. configs/paper.toml.",
                                           show_default=False)]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print exactly one JSON object on stdout.")]
RoundsOpt = Annotated[Optional[int], typer.Option("--rounds", min=1,
                                                  help="Rounds to run (default: [run].rounds).")]


def _load(path: Path) -> Config:
    return load(path)


@app.command()
def design(config: ConfigArg, json: JsonOpt = False) -> None:
    """Lemma 2, Lemma 3 and Theorem 1 for CONFIG: h bound, ||H||, rho(Hbar), C, R bounds."""
    from players.design import design as run

    cfg = _load(config)
    d = run(cfg.game, cfg.graph, cfg.algo)
    if json:
        return output.emit_json(d.json())
    output.emit_table(f"design of {config} (N = {d.n})", [
        ("Lemma 2 bound on h", d.h_bound), ("h", cfg.algo.h), ("||H||", d.H_norm),
        ("mu (Assumption 2)", d.mu), ("l (Assumption 1)", d.l), ("rho(Hbar)", d.rho_Hbar),
        ("admissible gamma1", f"({d.rho_Hbar:.6f}, 1)"), ("gamma1", d.gamma1),
        ("gamma = rho(Hbar)/gamma1", d.gamma), ("C_gamma", d.C_gamma), ("C (eq. 44)", d.C),
        ("(2R+1)/2 for x >= (36)", d.half_range_x), ("(2R+1)/2 for y >= (37)", d.half_range_y),
        ("smallest R for x", d.R_x_bound), ("smallest R for y", d.R_y_bound), ("R", d.R),
    ], d.warnings)


@app.command()
def schedule(config: ConfigArg, json: JsonOpt = False, rounds: RoundsOpt = None) -> None:
    """The DoS schedule of CONFIG: n(0,t), |Xi(0,t)|, tau_D, T, eta, kappa, resilience."""
    from jammer.dos import stats

    cfg = _load(config)
    k = rounds or cfg.rounds
    jammed = cfg.jammed(k)
    s = stats(cfg.schedule, k * cfg.Delta, cfg.Delta)
    out = {"rounds": k, "jammed_rounds": int(jammed.sum()), "transitions": s.transitions,
           "dos_duration_s": s.dos_duration_s, "tau_D": s.tau_D, "inv_T": s.inv_T, "eta": s.eta,
           "kappa": s.kappa, "resilience": s.resilience, "within_bound": s.within_bound,
           "horizon_s": s.horizon_s, "seed": cfg.dos.get("seed")}
    if json:
        return output.emit_json(out)
    output.emit_table(f"DoS schedule of {config} ({cfg.dos.get('kind', 'none')}) over "
                      f"{k} rounds = {s.horizon_s:g} s", [
        ("jammed rounds", f"{out['jammed_rounds']} ({out['jammed_rounds'] / k:.1%})"),
        ("n(0,t) transitions", s.transitions), ("|Xi(0,t)| (s)", s.dos_duration_s),
        ("tau_D (s)", s.tau_D), ("1/T", s.inv_T), ("eta", s.eta), ("kappa", s.kappa),
        ("1/T + Delta/tau_D", s.resilience),
        ("Theorem 1 (< 1)", "holds" if s.within_bound else "violated: convergence not guaranteed"),
    ])


@app.command()
def simulate(config: ConfigArg, rounds: RoundsOpt = None, json: JsonOpt = False) -> None:
    """Run CONFIG in one process (all players over the in-memory medium)."""
    from coordinator.simulate import simulate as run

    from .progress import Progress

    cfg = _load(config)
    k = rounds or cfg.rounds
    with Progress("simulate", k) as bar:
        res = run(cfg, k, progress=bar.update)
    if json:
        return output.emit_json(res)
    _print_summary(f"simulate {config}", res)


def _print_summary(title: str, res: dict) -> None:
    output.emit_table(title, [
        ("rounds", res["rounds"]), ("successful rounds", res["successful_rounds"]),
        ("x_final", res["x_final"]), ("x*", res["x_star"]), ("||x - x*||", res["error_final"]),
        ("theta_final", res["theta_final"]), ("max |Q| for x", res["max_abs_q_x"]),
        ("max |Q| for y", res["max_abs_q_y"]), ("saturations", res["saturations"]),
        ("bits per round", res["bits_per_round"]), ("wall (s)", res["wall_s"]),
        ("rounds/s", res["rounds_per_s"]),
    ])


def main(argv: list[str] | None = None) -> None:
    """Entry point: usage and config errors are one line on stderr and exit code 2."""
    cmd = typer.main.get_command(app)
    try:
        rc = cmd.main(args=argv, prog_name="qnash", standalone_mode=False)
    except ConfigError as e:
        _fail(f"qnash: config error: {e}")
    except typer.Abort:
        _fail("qnash: interrupted", 130)
    except typer.TyperException as e:  # click's usage errors, vendored by typer
        ctx = getattr(e, "ctx", None)
        if type(e).__name__ == "NoArgsIsHelpError" and ctx is not None:
            print(ctx.get_help())
            sys.exit(0)
        where = ctx.command_path if ctx is not None else "qnash"
        msg = " ".join(e.format_message().split())
        _fail(f"{where}: error: {msg} (see {where} --help)", getattr(e, "exit_code", 2))
    sys.exit(rc if isinstance(rc, int) else 0)


def _fail(line: str, code: int = 2) -> None:
    sys.stderr.write(line + "\n")
    sys.exit(code)
