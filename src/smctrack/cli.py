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


@main.command()
@click.argument("scenario")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              required=True, help="output folder")
@click.option("--figures/--no-figures", default=True,
              help="path overlays per trajectory and a bar chart per metric")
@_guard
def compare(scenario, out_dir, figures):
    """Run SCENARIO's controllers x trajectories ([compare] table) and rank them."""
    from .compare import compare as run
    from .study import resolve_scenario

    con = _console()
    sc = resolve_scenario(scenario)
    t0 = time.perf_counter()
    res = run(sc, out_dir, progress=lambda m: con.print(f"[dim]{m}[/dim]"), figures=figures)
    md = (Path(out_dir) / "ranking.md").read_text()
    overall = md.split("## Overall ranking", 1)[1].split("\n## ", 1)[0].strip()
    click.echo("Overall ranking (mean rank over trajectories x metrics, lower is better)\n")
    click.echo(overall + "\n")
    con.print(f"wrote {len(res['files'])} files to {out_dir} in {time.perf_counter() - t0:.1f} s")


@main.command()
@click.argument("source")
@click.option("--out", "out_file", type=click.Path(dir_okay=False, path_type=Path),
              required=True, help="FILE.gif or FILE.mp4 (FILE.png with --still)")
@click.option("--controller", default=None,
              help="label of the controller to simulate when SOURCE is a scenario "
                   "(default: the first)")
@click.option("--trajectory", default=None,
              help="with a scenario: run on this [trajectories.NAME] (start pose as in compare) "
                   "instead of [reference]")
@click.option("--frames", type=click.IntRange(2, 5000), default=100, show_default=True,
              help="number of frames, spread evenly over the run")
@click.option("--fps", type=click.FloatRange(0, 120, min_open=True), default=20.0,
              show_default=True, help="frames per second of the animation")
@click.option("--dpi", type=click.FloatRange(10, 600), default=100.0, show_default=True)
@click.option("--still", "still_t", type=float, default=None,
              help="write only the frame at this time [s], as a PNG")
@_guard
def animate(source, out_file, controller, trajectory, frames, fps, dpi, still_t):
    """Animate a run: SOURCE is a saved result (.npz from simulate --signals) or a scenario."""
    from . import animate as anim

    con = _console()
    t0 = time.perf_counter()
    anim.check_output(out_file, still=still_t is not None)  # before any simulation
    result, robot = _load_run(source, controller, trajectory, con)
    if still_t is not None:
        path = anim.still(result, out_file, still_t, dpi=dpi, robot=robot)
    else:
        con.print(f"[dim]drawing {frames} frames[/dim]")
        path = anim.animate(result, out_file, frames=frames, fps=fps, dpi=dpi, robot=robot)
    con.print(f"wrote {path} in {time.perf_counter() - t0:.1f} s")


def _load_run(source: str, controller: str | None, trajectory: str | None, con):
    """(Result, RobotParams or None) from a saved .npz or by simulating a scenario."""
    from .result import Result

    p = Path(source)
    if p.suffix == ".npz":
        if controller is not None or trajectory is not None:
            raise ValueError("controller: --controller and --trajectory only apply when SOURCE "
                             "is a scenario")
        if not p.is_file():
            raise ValueError(f"{p}: no such file")
        return Result.load(p), None  # ResultFileError: "FILE: not a saved smctrack result: ..."
    from .simulate import simulate
    from .study import resolve_scenario

    sc = resolve_scenario(source)
    label = controller or next(iter(sc.controllers))
    if label not in sc.controllers:
        raise ValueError(f"controller: '{label}' is not in the scenario "
                         f"(known: {', '.join(sc.controllers)})")
    setup = sc.setups([label])[0]
    if trajectory is not None:
        from dataclasses import replace

        from .compare import compare_plan, start_state

        if trajectory not in sc.trajectories:
            raise ValueError(f"trajectory: '{trajectory}' is not in the scenario's "
                             f"[trajectories] (known: {', '.join(sc.trajectories) or 'none'})")
        curve = sc.trajectories[trajectory]
        setup = replace(setup, reference=curve,
                        initial=start_state(sc, curve, compare_plan(sc).initial, setup.t0))
    con.print(f"[dim]simulating {label} (h = {setup.period:g} s)[/dim]")
    return simulate(setup), sc.robot


@main.command()
@click.argument("scenario")
@click.option("--runs", type=click.IntRange(1, 10_000_000), default=None,
              help="number of runs (default: the scenario's sweep.runs)")
@click.option("--seed", type=click.IntRange(0), default=None,
              help="root seed (default: the scenario's sweep.seed)")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              required=True, help="output folder")
@click.option("--chunk-size", type=click.IntRange(1, 100_000), default=256, show_default=True,
              help="runs per chunk file")
@click.option("--resume", is_flag=True, help="keep finished chunks of an interrupted sweep")
@click.option("--scheduler", default=None, help="Dask distributed scheduler address")
@click.option("--figures/--no-figures", default=True, help="distribution and worst-run plots")
@_guard
def sweep(scenario, runs, seed, out_dir, chunk_size, resume, scheduler, figures):
    """Monte-Carlo sweep over the distributions of SCENARIO's [sweep.vary] table."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from .scenario import dump_scenario
    from .study import resolve_scenario
    from .sweep import SweepPlan, read_rows, run_sweep, summary_markdown, worst_run_results

    sc = resolve_scenario(scenario)
    if sc.sweep is None:
        raise ValueError(f"{scenario}: sweep: the scenario has no [sweep.vary] table")
    plan = SweepPlan(dump_scenario(sc), runs or sc.sweep.runs,
                     sc.sweep.seed if seed is None else seed, chunk_size)
    con = _console()
    columns = (TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]} runs/s"), TimeElapsedColumn(), TextColumn("ETA"),
               TimeRemainingColumn())
    t0 = time.perf_counter()
    with Progress(*columns, console=con, transient=False) as bar:
        task = bar.add_task("sweep", total=plan.runs, rate="-")
        start = {}

        def progress(done, total):
            start.setdefault("done", done)
            dt = time.perf_counter() - t0
            rate = (done - start["done"]) / dt if dt > 0 and done > start["done"] else 0.0
            bar.update(task, completed=done, rate=f"{rate:.0f}" if rate else "-")

        summary = run_sweep(plan, out_dir, resume=resume, scheduler=scheduler, progress=progress)
    if figures:
        from .plots import sweep_figures

        rows = read_rows(Path(out_dir) / "runs.csv")
        sweep_figures(rows, worst_run_results(plan, summary["worst"]), out_dir)
    click.echo(summary_markdown(summary))
    con.print(f"wrote {out_dir} in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":  # pragma: no cover
    main()
