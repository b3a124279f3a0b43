"""Command line: thin wrappers that parse, call the library and print."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from . import __version__

__all__ = ["main"]


def _console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def _fail(lines, code: int = 2):
    for line in lines:
        click.echo(f"error: {line}", err=True)
    sys.exit(code)


def _guard(fn):
    """Turn the library's validation errors into one line each and exit status 2.

    Input problems exit with status 2, failures to write the outputs (or out of memory) with 1;
    neither prints a traceback.
    """
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from pydantic import ValidationError

        from .scenario import ScenarioError

        try:
            return fn(*args, **kwargs)
        except ScenarioError as exc:
            _fail(exc.lines)
        except ValidationError as exc:
            _fail([f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()])
        except ValueError as exc:
            _fail([str(exc)])
        except OSError as exc:
            where = f"{exc.filename}: " if exc.filename else ""
            _fail([f"cannot write the outputs: {where}{exc.strerror or exc}"], code=1)
        except MemoryError:
            _fail(["out of memory: use a shorter final_time or a longer control.period"], code=1)

    return wrapper


def _run_notes(metrics: dict, scenario, diverged_suffix: str = "") -> list[str]:
    """One warning per run that did not simply finish: diverged (when) or hit the torque limit."""
    notes = []
    for label, m in metrics.items():
        if m["status"] == "diverged":
            notes.append(f"{label}: diverged at t = {m['t_stop']:g} s (state non-finite or beyond "
                         f"control.state_bound = {scenario.control.state_bound:g}); its metrics "
                         f"are null{diverged_suffix}")
        elif m["status"] == "saturated":
            notes.append(f"{label}: hit the torque limit "
                         f"({scenario.control.torque_limit:g} N m) during the run")
    return notes


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="smctrack")
def main():
    """smctrack: sliding-mode path tracking of wheeled mobile robots."""


@main.command()
@click.argument("scenario")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              required=True, help="output folder")
@click.option("--signals/--no-signals", default=False,
              help="also save every signal of every run (.npz)")
@click.option("--figures/--no-figures", default=True, help="write Figs. 2-7 style plots")
@_guard
def simulate(scenario, out_dir, signals, figures):
    """Run every controller of SCENARIO (a .toml file or a built-in name)."""
    from .report import metrics_table_markdown
    from .study import metrics_document, resolve_scenario, run_scenario, write_run_outputs

    con = _console()
    sc = resolve_scenario(scenario)
    t0 = time.perf_counter()
    results = run_scenario(sc, progress=lambda m: con.print(f"[dim]{m}[/dim]"))
    write_run_outputs(sc, results, out_dir, signals=signals)
    if figures:
        from .plots import paper_figures

        paper_figures(results, out_dir, sc.disturbance.pulses)
    doc = metrics_document(sc, results)
    click.echo(metrics_table_markdown(doc["controllers"]))
    for note in _run_notes(doc["controllers"], sc):
        click.echo(f"warning: {note}", err=True)
    con.print(f"wrote {out_dir} in {time.perf_counter() - t0:.1f} s")


@main.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("out/reproduce"), show_default=True, help="output folder")
@click.option("--scenario", default="paper", show_default=True,
              help="scenario file or built-in name")
@click.option("--sensitivity/--no-sensitivity", default=True,
              help="rerun at h = 0.1 ms and with a boundary layer")
@click.option("--signals/--no-signals", default=False, help="save every signal (.npz)")
@_guard
def reproduce(out_dir, scenario, sensitivity, signals):
    """Reproduce the paper's simulation study: Table I, Figs. 2-7, claims, sensitivity."""
    from .claims import claims_markdown
    from .study import reproduce as run
    from .study import resolve_scenario

    con = _console()
    t0 = time.perf_counter()
    sc = resolve_scenario(scenario)
    missing = sorted({"ntsm", "nftsm", "tntsm"} - set(sc.controllers))
    if missing:  # checked before anything is written
        _fail([f"{scenario}: controllers: reproduce needs tables ntsm, nftsm and tntsm; "
               f"missing {', '.join(missing)}"])
    if sensitivity:  # the variants must be valid too, before anything is written
        from .scenario import ScenarioError
        from .study import SENSITIVITY_VARIANTS, _variant

        for label, changes in SENSITIVITY_VARIANTS.items():
            try:
                _variant(sc, changes)
            except ScenarioError as exc:
                _fail([f"{scenario}: {ln.removeprefix(f'{sc.name} (changed): ')} (in the "
                       f"sensitivity run '{label}'; use --no-sensitivity to skip it)"
                       for ln in exc.lines])
    res = run(out_dir, sc, progress=lambda m: con.print(f"[dim]{m}[/dim]"),
              sensitivity=sensitivity, signals=signals)
    table = (Path(out_dir) / "table.md").read_text()
    click.echo(table)
    click.echo("\n".join(claims_markdown(res["claims"]).splitlines()[:4 + len(res["claims"]) + 2]))
    for note in _run_notes(res["metrics"], sc, "; the claims are inconclusive"):
        click.echo(f"warning: {note}", err=True)
    con.print(f"wrote {len(res['files'])} files to {out_dir} in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":  # pragma: no cover
    main()
