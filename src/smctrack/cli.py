"""Command line: thin wrappers that parse, call the library and print."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path

import click

from .signals import SignalLatch, Terminated, exit_code, installed, what_was_left

__all__ = ["main"]


def _console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def _fail(lines, code: int = 2):
    for line in lines:
        click.echo(f"error: {line}", err=True)
    sys.exit(code)


#: the exit status of a job that ran to its end (its outputs complete) but whose runs diverged
#: (simulate, reproduce, compare: any run; sweep: at least --fail-on of them; tune: every trial
#: of a controller failed); docs/outputs.md "Exit codes"
DIVERGED_EXIT = 3


def _finish(
    con, wrote: str, runs: int, diverged: int, noun: str = "runs", fail=None, share=False
) -> None:
    """The command's last line, ``wrote ...; N runs, K diverged`` (``share``: with the
    percentage); exit status :data:`DIVERGED_EXIT` when ``fail`` (default: any run diverged),
    which the line says."""
    fail = diverged > 0 if fail is None else fail
    what = "failed" if noun.startswith("trials") else "diverged"
    tail = f"{runs} {noun}, " + (f"{diverged} {what}" if diverged else f"none {what}")
    if share and diverged:
        tail += f" ({100 * diverged / runs:.3g}%)"
    if fail:
        tail += f" (exit status {DIVERGED_EXIT})"
    con.print(f"{wrote}; {tail}", markup=False, highlight=False, soft_wrap=True)
    if fail:
        raise click.exceptions.Exit(DIVERGED_EXIT)


def _count_diverged(metrics) -> tuple[int, int]:
    """(runs, diverged runs) of a ``{label: metrics}`` document."""
    return len(metrics), sum(m.get("status") == "diverged" for m in metrics.values())


_OOM_HINTS = {
    "sweep": "out of memory in the sweep: use a smaller --chunk-size (memory of the simulations "
    "in flight) or fewer --runs (memory of the aggregation)",
    "animate": "out of memory while simulating or drawing: use a shorter final_time, a longer "
    "control.period, fewer --frames or a lower --dpi",
}
_OOM_DEFAULT = (
    "out of memory while simulating: the runs have too many samples; use a shorter "
    "final_time or a longer control.period"
)


def _guard(fn):
    """Turn the library's validation errors into one line each and exit status 2.

    Input problems (and an output folder that cannot be used as asked) exit with status 2,
    failures to write the outputs (or out of memory) with 1; neither prints a traceback.
    """
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        source = kwargs.get("scenario") or kwargs.get("source")
        try:
            try:
                return fn(*args, **kwargs)
            except Exception:
                _check_signals()  # an error after a Ctrl-C or SIGTERM ends as that signal
                raise
        except (ValueError, OSError, RuntimeError, MemoryError) as exc:
            _fail_for(exc, source, fn.__name__)
            raise

    return wrapper


def _fail_for(exc: Exception, source: str | None, command: str) -> None:
    """Exits with the one line (or lines) of a validation error, an unusable output folder,
    an unreadable input or a failure to write (status 2, or 1 for writes and memory); returns
    for any other error.  Tells them apart by the modules already loaded (an error of a module
    that was never imported cannot have been raised), so that a bad argument is reported
    without importing pydantic or the simulator."""
    pydantic = sys.modules.get("pydantic")
    scenario = sys.modules.get("smctrack.studies.scenario")
    outdir = sys.modules.get("smctrack.output.outdir")
    sweep = sys.modules.get("smctrack.studies.sweep")

    if sweep is not None and isinstance(exc, sweep.ClusterLost):  # a Dask cluster gone: not
        _fail([str(exc)], code=1)  # bad input
    elif scenario is not None and isinstance(exc, scenario.ScenarioError):
        _fail(exc.lines)
    elif pydantic is not None and isinstance(exc, pydantic.ValidationError):
        from .studies.scenario import validation_error_lines

        _fail(validation_error_lines(exc, source))
    elif outdir is not None and isinstance(exc, outdir.OutputError):
        _fail([str(exc)])
    elif isinstance(exc, ValueError):
        _fail([_with_source(str(exc), source)])
    elif isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        _fail([f"cannot write the outputs: {where}{exc.strerror or exc}"], code=1)
    elif isinstance(exc, RecursionError):
        _fail([f"{source or 'input'}: nested too deeply to read"])
    elif isinstance(exc, MemoryError):
        hint = (
            str(exc)
            if str(exc).startswith("out of memory")
            else _OOM_HINTS.get(command, _OOM_DEFAULT)
        )
        _fail([hint], code=1)


def _with_source(message: str, source: str | None) -> str:
    """``message`` prefixed with the scenario's file (or built-in name) when it is about one of
    the scenario's fields (a problem found while running, e.g. building a reference robot)."""
    if not source or "smctrack.studies.scenario" not in sys.modules:
        return message  # (no scenario was read)
    from .studies.scenario import Scenario

    head = message.split(":", 1)[0].split(".", 1)[0]
    if source and head in Scenario.model_fields and not message.startswith(f"{source}:"):
        return f"{source}: {message}"
    return message


def _run_notes(
    metrics: dict, scenario, diverged_suffix: str = "", results: dict | None = None
) -> list[str]:
    """One warning per run that did not simply finish: diverged (when, and why where the plant
    says: ``meta["diverged_reason"]`` of its result) or hit the torque limit."""
    notes = []
    for label, m in metrics.items():
        if m["status"] == "diverged":
            why = (results or {}).get(label)
            why = why.meta.get("diverged_reason") if why is not None else None
            why = why or (
                f"state non-finite or beyond control.state_bound = {scenario.control.state_bound:g}"
            )
            notes.append(
                f"{label}: diverged at t = {m['t_stop']:g} s ({why}); its metrics "
                f"are null{diverged_suffix}"
            )
        elif m["status"] == "saturated":
            notes.append(f"{label}: {_saturation_note(m, scenario)}")
    return notes


def _compile_notice(
    con, scenario, batch: bool = False, processes: int = 1, loop: bool = True
) -> None:
    """Say so before a run that must first compile its kernels (first run of these sources):
    the seconds measured on an idle host
    (:data:`~smctrack.studies.precompile.COMPILE_SECONDS`), scaled by this host's load
    (:func:`~smctrack.studies.precompile.load_factor`) and saying so;
    ``processes``: how many may compile a sweep's kernels (:mod:`smctrack.studies.precompile`),
    ``loop``: whether a sweep compiles the closed loop (its worst-run figures)."""
    from .studies.precompile import COMPILE_HOST, compile_plan, host_load, load_factor

    seconds, n = compile_plan(scenario, batch=batch, processes=processes, loop=loop)
    if seconds > 0:
        where = f" in {n} processes" if n > 1 else ""
        load, cores = host_load()
        factor = load_factor(n, load, cores)
        if factor < 1.25:  # (within the spread of the measurement)
            basis = f"; measured on {COMPILE_HOST}"
        else:
            basis = (
                f": {seconds:.0f} s on {COMPILE_HOST}, longer at this host's load of "
                f"{load:.1f} on {cores} cores"
            )
            seconds *= factor
        con.print(f"compiling kernels (first run only, about {seconds:.0f} s{where}{basis})")


@contextlib.contextmanager
def _compiling_status(con):
    """While numba compiles a kernel that is neither in memory nor in the kernel cache on disk
    (:func:`smctrack.kernel.jitcache.needs_compile`): the status "compiling (first run only)" on
    stderr.  Cache loads and numba's retyping of ``literally`` arguments show nothing."""
    from numba.core import event, types

    from .kernel.jitcache import needs_compile

    class Listener(event.Listener):
        depth = 0
        status = None

        def on_start(self, ev):
            self.depth += 1
            if self.depth > 1 or self.status is not None:
                return  # a helper compiled inside a kernel's compilation
            lits = {
                i: a.literal_value
                for i, a in enumerate(ev.data.get("args", ()))
                if isinstance(a, types.Literal)
            }
            if needs_compile(ev.data["dispatcher"], lits):
                self.status = _compiling_status_line(con)
                self.status.start()

        def on_end(self, ev):
            self.depth -= 1
            if self.depth == 0 and self.status is not None:
                self.status.stop()
                self.status = None

    listener = Listener()
    event.register("numba:compile", listener)
    try:
        yield
    finally:
        event.unregister("numba:compile", listener)
        if listener.status is not None:
            listener.status.stop()


def _compiling_status_line(con):
    """The status "compiling (first run only)" (while other processes compile)."""
    return con.status("compiling (first run only)")


def _instrumented(fn):
    """The command runs under :func:`_compiling_status`; with ``--profile`` it also prints the
    seconds of its phases and compilations (:mod:`smctrack.engine.profiling`) to stderr."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, profile: bool = False, **kwargs):
        con = _console()
        if not profile:
            with _compiling_status(con):
                return fn(*args, **kwargs)
        from .engine.profiling import profiling

        try:
            with profiling() as prof, _compiling_status(con):
                out = fn(*args, **kwargs)
        except click.exceptions.Exit:  # finished, with diverged runs (DIVERGED_EXIT)
            con.print(prof.table())
            raise
        con.print(prof.table())
        return out

    return click.option(
        "--profile",
        is_flag=True,
        help="print the seconds of each phase (compile, reference, kernel, figures, writing) "
        "and of each compiled kernel to stderr",
    )(wrapper)


def _parquet_note(name: str) -> None:
    """One line when a Parquet table was skipped for want of pyarrow (smctrack.output.tables)."""
    from .output.tables import MISSING_NOTE, have_pyarrow

    if not have_pyarrow():
        click.echo(MISSING_NOTE.format(name=name), err=True)


def _no_effect_notes(sc) -> list[str]:
    """A ``note:`` line for each field the scenario sets that the chosen plant ignores: the
    ``[plant]`` fields (other than kind) on the reduced plant, in [compare.conditions] and
    [sweep.vary]; ``[sweep] precision`` on the MuJoCo plant (it has no batch kernel)."""
    out = []
    if sc.plant.kind == "reduced":
        conds = (sc.compare.conditions if sc.compare else None) or {}
        for name, cond in conds.items():
            paths = [p for p in cond.overrides if p.startswith("plant.")]
            if paths:
                out.append(
                    f"note: compare.conditions.{name}: {', '.join(paths)} change only the MuJoCo "
                    "plant; on the reduced plant they have no effect"
                )
        paths = [p for p in (sc.sweep.vary if sc.sweep else {}) if p.startswith("plant.")]
        if paths:
            out.append(
                f"note: sweep.vary: {', '.join(paths)} change only the MuJoCo plant; on the "
                "reduced plant they have no effect"
            )
    elif sc.sweep is not None and sc.sweep.precision == "fast":
        out.append(
            f'note: sweep.precision: "fast" applies to the batch kernel; the {sc.plant.kind} '
            "plant runs the engine, at its own precision"
        )
    return out


def _saturation_note(m: dict, scenario) -> str:
    """Which limit a saturated run hit: the torque limit bounds the commanded torque, a motor's
    applied torque can overshoot it (metrics.py); otherwise the motor voltage saturated."""
    lim = scenario.control.torque_limit
    cmd, applied = m.get("peak_abs_torque_command"), m.get("peak_abs_torque")
    peaks = (
        ""
        if cmd is None or applied is None
        else (
            f" (control.torque_limit bounds the commanded torque: peak commanded {cmd:.4g} N m, "
            f"peak applied {applied:.4g} N m)"
        )
    )
    if lim is not None and cmd is not None and cmd >= lim * (1 - 1e-12):
        return f"hit the torque limit ({lim:g} N m) during the run{peaks}"
    v_max = scenario.motor.v_max if scenario.motor is not None else float("nan")
    return f"the motor voltage reached motor.v_max ({v_max:g} V) during the run{peaks}"


_LATCH = "smctrack.signals"  # the command's _SignalLatch in click's ctx.meta


def _latch() -> SignalLatch | None:
    """The running command's :class:`_SignalLatch`, if any."""
    ctx = click.get_current_context(silent=True)
    return ctx.meta.get(_LATCH) if ctx is not None else None


def _check_signals() -> None:
    """Raises a signal the running command received but lost (see :class:`_SignalLatch`)."""
    latch = _latch()
    if latch is not None:
        latch.check()


def _signal_fired() -> bool:
    """Whether the running command received SIGINT or SIGTERM (:meth:`_SignalLatch.fired`)."""
    latch = _latch()
    return latch is not None and latch.fired()


class _UsageLine(click.UsageError):
    """A bad option or argument as one ``error:`` line naming the help to read (exit status 2,
    as click's own usage errors; click prints a usage block of four lines)."""

    def show(self, file=None) -> None:
        ctx = self.ctx
        where = f" (see '{ctx.command_path if ctx is not None else 'smctrack'} --help')"
        message = " ".join(self.format_message().split()).rstrip(".")
        click.echo(f"error: {message}{where}", file=file, err=file is None)


def _one_line_usage(exc: click.UsageError) -> click.UsageError:
    """``exc`` as a :class:`_UsageLine` (the help shown for a bare ``smctrack`` stays)."""
    if isinstance(exc, _UsageLine | click.exceptions.NoArgsIsHelpError):
        return exc
    message = exc.format_message()
    if isinstance(exc, click.NoSuchOption) and exc.ctx is not None:
        field = _scenario_field(exc.option_name)
        if field and any(p.name == "sets" for p in exc.ctx.command.params):
            message += f" (to change the scenario's {field}: --set {field}=VALUE)"
    return _UsageLine(message, ctx=exc.ctx)


def _scenario_field(option: str) -> str | None:
    """The dotted scenario field an unknown option such as ``--final-time`` or
    ``--control.period`` names (read from the paper scenario's file: no schema is imported for
    a usage error), else None."""
    import tomllib

    from .studies.builtins import builtin_scenario_text

    want = option.lstrip("-").replace("-", "_")
    paths: set[str] = set()

    def walk(table: dict, prefix: str) -> None:
        for k, v in table.items():
            paths.add(prefix + k)
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")

    try:
        walk(tomllib.loads(builtin_scenario_text("paper")), "")
    except (ValueError, OSError):  # pragma: no cover - the shipped file
        return None
    if want in paths:
        return want
    tails = sorted(p for p in paths if p.rsplit(".", 1)[-1] == want and "." in p)
    return tails[0] if len(tails) == 1 else None


class _Group(click.Group):
    """The command group: Ctrl-C exits with status 130 and SIGTERM with 143, each with one line
    (a sweep says how many chunks it kept), never a traceback; a usage error is one line."""

    def make_context(self, info_name, args, parent=None, **extra):
        try:
            return super().make_context(info_name, args, parent, **extra)
        except click.UsageError as exc:  # the group's own options
            raise _one_line_usage(exc) from None

    def invoke(self, ctx):
        import signal

        from .output.outdir import completion_check, recording_completions

        latch = installed()  # the entry point's (smctrack.__main__), in place since start-up
        own = latch is None
        if latch is None:  # called as a function (tests, scripts): handlers for this call
            latch = SignalLatch().install()
        ctx.meta[_LATCH] = latch
        completed: list = []
        hook = sys.unraisablehook
        sys.unraisablehook = latch.unraisable(hook)
        try:
            try:
                # (a signal during start-up raises on entry; no folder is complete after a
                # signal; which ones completed before it)
                with (
                    latch.raising(),
                    completion_check(latch.check),
                    recording_completions() as completed,
                ):
                    latch.completed = completed
                    try:
                        return super().invoke(ctx)
                    except click.UsageError as exc:  # a command's options and arguments
                        raise _one_line_usage(exc) from None
            except Exception:
                latch.check()  # an error after the signal is the signal's (see fired())
                raise
        except KeyboardInterrupt as exc:
            chain = _chain(exc)  # (a sweep re-raises the signal's exception as SweepInterrupted)
            term = latch.signum == signal.SIGTERM or any(isinstance(e, Terminated) for e in chain)
            code, what = exit_code(signal.SIGTERM if term else signal.SIGINT)
            note = _interrupt_note(chain, ctx.invoked_subcommand, completed)
            click.echo(f"{what}: {note}", err=True)
            latch.reported = True
            raise click.exceptions.Exit(code) from None
        finally:
            sys.unraisablehook = hook
            if own:
                latch.restore()


def _chain(exc: BaseException | None) -> list[BaseException]:
    """``exc`` and the exceptions it was raised from or during."""
    out: list[BaseException] = []
    while exc is not None and exc not in out:
        out.append(exc)
        exc = exc.__cause__ or exc.__context__
    return out


def _interrupt_note(
    chain: list[BaseException], command: str | None = None, completed: list | None = None
) -> str:
    """What the interrupt left: from the exception ``chain`` (tagged by
    :func:`smctrack.output.outdir.output_folder`: ``left_incomplete`` or ``nothing_written``)
    and the folders ``completed`` before it."""
    # (imports nothing: a signal can land inside an import and leave its module half-made)
    sweep = sys.modules.get("smctrack.studies.sweep")  # no SweepInterrupted without it
    for e in chain:
        if sweep is not None and isinstance(e, sweep.SweepInterrupted):
            return f"kept {e.done_chunks} of {e.total_chunks} chunks; rerun with --resume to finish"

    def tagged(name: str) -> bool:
        return any(getattr(e, name, False) for e in chain)

    if tagged("left_incomplete"):
        if tagged("tune_interrupted"):
            return "every finished trial is in the study; rerun with --resume to continue"
        how = " with --resume" if command in ("sweep", "tune") else ""  # (as the INCOMPLETE file)
        return f"the output folder is marked INCOMPLETE; rerun the command{how} to complete it"
    return what_was_left([] if tagged("nothing_written") else completed or [])


def _progress_line(con, message: str) -> None:
    """A dim progress line; first raises a signal Python dropped (:class:`_SignalLatch`), so the
    job ends before its next run rather than at its end."""
    _check_signals()
    con.print(f"[dim]{message}[/dim]")


_out_dir_option = click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    required=True,
    help="output folder",
)

_overwrite_option = click.option(
    "--overwrite",
    is_flag=True,
    help="write into a folder that holds another job's outputs or other files: first remove the "
    "files an earlier smctrack job wrote there (and nothing else)",
)


def _format_option(fn):
    """``--format png|pdf|svg``: the format of the command's figures (the command runs inside
    :func:`smctrack.output.style.figure_format`)."""
    import functools

    @functools.wraps(fn)
    def run(*args, fig_format: str = "png", **kwargs):
        from .output.style import figure_format

        with figure_format(fig_format):
            return fn(*args, **kwargs)

    return click.option(
        "--format",
        "fig_format",
        type=click.Choice(["png", "pdf", "svg"]),
        default="png",
        show_default=True,
        help="figure format: png, or vector pdf / svg (a command's report.html embeds png and "
        "svg figures and links pdf ones)",
    )(run)


_plant_option = click.option(
    "--plant",
    type=click.Choice(["reduced", "mujoco"]),
    default=None,
    help="the plant to drive (default: the scenario's [plant] kind; mujoco needs the "
    "smctrack[mujoco] extra)",
)


_set_option = click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="PATH=VALUE",
    help="change a field of the scenario, validated as the file is (repeatable): "
    "final_time=5, control.period=2e-3, controllers.ntsm.eta=2.5, controllers.*.switching=sat",
)

_controllers_option = click.option(
    "--controller",
    "controllers",
    multiple=True,
    metavar="LABEL",
    help="run only this controller (repeatable; its label, or its law's title such as T-NTSM)",
)


def _resolve(source, sets=(), controllers=()):
    """The scenario ``source`` (a file or a built-in name) with ``--set`` and ``--controller``
    applied, validated; errors name the source and the options."""
    from .studies.reproduce import resolve_scenario

    sc = resolve_scenario(source)
    if sets:
        sc = sc.with_settings(sets, str(source))
    if controllers:
        sc = sc.with_controllers(
            controllers, f"{source} (with --controller {' '.join(controllers)})"
        )
    return sc


def _with_plant(sc, plant: str | None, source: str | None = None):
    """The scenario with ``[plant] kind`` replaced by ``--plant`` (validated again; its other
    ``[plant]`` fields kept); errors name ``source`` (the file or built-in name) and the option."""
    return _with_options(sc, source, plant=plant)


def _with_options(
    sc, source: str | None, plant: str | None = None, table: str = "", precision: str | None = None
):
    """The scenario with ``--plant`` (``[plant] kind``, the table's other fields kept) and
    ``--precision`` (``[table] precision``, see :func:`_with_precision`) applied, validated
    again; an error line names ``source`` and the options, e.g.
    ``realistic (with --plant mujoco): plant.timestep: ...``."""
    update: dict = {}
    given = []
    if plant is not None:
        update["plant"] = {**sc.plant.model_dump(mode="python"), "kind": plant}
        given.append(f"--plant {plant}")
    if precision is not None and not (table == "sweep" and sc.sweep is None):
        update[table] = {"precision": None if precision == "exact" else precision}
        given.append(f"--precision {precision}")
    if not update:
        return sc
    return sc.with_changes(f"{source or sc.name} (with {' '.join(given)})", **update)


def _precision_option(table: str):
    return click.option(
        "--precision",
        type=click.Choice(["exact", "fast"]),
        default=None,
        help=f"batch kernel (default: the scenario's {table}.precision, else exact): fast = "
        "fast-math, metrics within 1e-10 relative (docs/results.md)",
    )


def _with_precision(sc, table: str, precision: str | None, source: str | None = None):
    """The scenario with ``[table] precision`` replaced by ``--precision`` ("exact" as the
    field's default, None, so that the scenario text is the same as without the option; a
    missing [sweep] table is left for the sweep to report)."""
    return _with_options(sc, source, table=table, precision=precision)


def _print_version(ctx, param, value) -> None:
    """``--version``: the installed package's version, looked up only when asked (reading the
    package metadata costs a tenth of a second)."""
    if not value or ctx.resilient_parsing:
        return
    from . import __version__

    click.echo(f"smctrack, version {__version__}")
    ctx.exit()


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--version",
    is_flag=True,
    expose_value=False,
    is_eager=True,
    callback=_print_version,
    help="Show the version and exit.",
)
def main():
    """smctrack: sliding-mode path tracking of wheeled mobile robots.

    SCENARIO is a TOML file or the name of a built-in scenario (smctrack scenarios lists them).
    Every command writes only into its --out folder; bad input gives one "error:" line per
    problem and exit status 2.

    \b
    Examples:
      smctrack scenarios                         # the built-in scenarios
      smctrack show paper > my.toml              # a complete scenario file to edit
      smctrack reproduce --out out/reproduce     # the paper's study
      smctrack simulate my.toml --out out/my     # every controller of a scenario
      smctrack compare realistic --out out/cmp   # controllers x paths, ranked
      smctrack sweep paper --runs 200 --out out/sweep
      smctrack tune paper --controller tntsm --trials 200 --out out/tune
      smctrack validate out/tune/best.toml --out out/validate   # robustness checks
      smctrack excite paper --out out/ex         # an excitation for your robot
      smctrack identify log.csv --out out/id     # your robot's parameters from a log
      smctrack animate paper --out run.gif --controller tntsm

    Run "smctrack COMMAND --help" for the options of a command.
    """


@main.command(short_help="List the built-in scenarios, one line each.")
def scenarios():
    """List the built-in scenarios (name and description), one line each.

    \b
    Example:
      smctrack scenarios
    """
    from .studies.builtins import builtin_descriptions

    items = builtin_descriptions()
    width = max(map(len, items))
    for name, description in items.items():
        click.echo(f"{name:<{width}}  {description}")


@main.command(short_help="Print a built-in scenario's TOML file.")
@click.argument("name")
@_guard
def show(name):
    """Print the TOML file of the built-in scenario NAME as shipped (with its comments), ready
    to redirect into a file and edit; data files it names (the library's CSV path) are given by
    their absolute path, so the file runs from any folder.

    \b
    Example:
      smctrack show paper > my.toml && smctrack simulate my.toml --out out/my
    """
    from .studies.builtins import builtin_scenario_text

    click.echo(builtin_scenario_text(name, portable=True), nl=False)


@main.command(short_help="Run every controller of a scenario.")
@click.argument("scenario")
@_out_dir_option
@click.option(
    "--signals/--no-signals", default=False, help="also save every signal of every run (.npz)"
)
@click.option("--figures/--no-figures", default=True, help="write Figs. 2-7 style plots")
@_plant_option
@_set_option
@_controllers_option
@_format_option
@_overwrite_option
@_guard
@_instrumented
def simulate(scenario, out_dir, signals, figures, plant, sets, controllers, overwrite):
    """Run every controller of SCENARIO (a .toml file or a built-in name): metrics.json,
    a metrics table and Figs. 2-7 style plots in --out.

    \b
    Examples:
      smctrack simulate paper --out out/paper
      smctrack simulate my.toml --out out/my --signals --no-figures
      smctrack simulate paper --out out/short --set final_time=5 --controller tntsm
    """
    from .engine.memory import check_runs_memory
    from .output.outdir import job_fingerprint, output_folder
    from .output.report import metrics_table_markdown
    from .studies.reproduce import (
        metrics_document,
        run_scenario,
        write_run_outputs,
    )

    con = _console()
    sc = _with_plant(_resolve(scenario, sets, controllers), plant, scenario)
    check_runs_memory(sc, signals=signals, figures=figures)  # before any notice or folder
    _compile_notice(con, sc)
    t0 = time.perf_counter()
    job = job_fingerprint("simulate", sc, signals=signals, figures=figures)
    with output_folder(out_dir, "simulate", job, overwrite=overwrite) as out:
        results = run_scenario(sc, progress=lambda m: _progress_line(con, m))
        write_run_outputs(sc, results, out_dir, signals=signals)
        if figures:
            from .engine.profiling import phase
            from .output.plots import paper_figures

            with phase("figures"):
                out.record(paper_figures(results, out_dir, sc.disturbance.pulses))
    doc = metrics_document(sc, results)
    click.echo(metrics_table_markdown(doc["controllers"]))
    for note in _run_notes(doc["controllers"], sc, results=results):
        click.echo(f"warning: {note}", err=True)
    _finish(
        con,
        f"wrote {out_dir} in {time.perf_counter() - t0:.1f} s",
        *_count_diverged(doc["controllers"]),
    )


@main.command(short_help="Reproduce the paper's study (Table I, Figs. 2-7, claims).")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("out/reproduce"),
    show_default=True,
    help="output folder",
)
@click.option(
    "--scenario", default="paper", show_default=True, help="scenario file or built-in name"
)
@click.option(
    "--sensitivity/--no-sensitivity",
    default=True,
    help="rerun at h = 0.1 ms and with a boundary layer",
)
@click.option("--signals/--no-signals", default=False, help="save every signal (.npz)")
@click.option(
    "--realism/--no-realism",
    default=False,
    help="also re-check the claims with the realism pack (robot-realistic) on the reduced and "
    "the MuJoCo plant: columns of claims.md (needs the mujoco extra)",
)
@_set_option
@_format_option
@_overwrite_option
@_guard
@_instrumented
def reproduce(out_dir, scenario, sensitivity, signals, realism, sets, overwrite):
    """Reproduce the paper's simulation study: Table I, Figs. 2-7, the claims with verdicts,
    the sensitivity study and report.html, in --out.

    \b
    Examples:
      smctrack reproduce --out out/reproduce
      smctrack reproduce --scenario my.toml --out out/mine --no-sensitivity
      smctrack reproduce --out out/reproduce --realism   # claims with the realism pack too
    """
    from .studies.claims import claims_markdown
    from .studies.reproduce import SENSITIVITY_VARIANTS, check_reproducible
    from .studies.reproduce import reproduce as run

    con = _console()
    t0 = time.perf_counter()
    sc = _resolve(scenario, sets)
    check_reproducible(sc, sensitivity, source=str(scenario))  # before anything is written
    _compile_notice(con, sc)
    res = run(
        out_dir,
        sc,
        progress=lambda m: _progress_line(con, m),
        sensitivity=sensitivity,
        signals=signals,
        overwrite=overwrite,
        realism=realism,
    )
    table = (Path(out_dir) / "table.md").read_text()
    click.echo(table)
    summary = claims_markdown(res["claims"], columns=res.get("realism"))
    click.echo("\n".join(summary.splitlines()[: 4 + len(res["claims"]) + 2]))
    for note in _run_notes(res["metrics"], sc, "; the claims are inconclusive"):
        click.echo(f"warning: {note}", err=True)
    runs, diverged = _count_diverged(res["metrics"])
    for variant, entry in res["sensitivity"].items():  # (the first is the study itself)
        if SENSITIVITY_VARIANTS.get(variant):
            n, k = _count_diverged(entry["metrics"])
            runs, diverged = runs + n, diverged + k
            if k:
                click.echo(
                    f"warning: sensitivity study {variant!r}: {k} of {n} runs diverged", err=True
                )
    wrote = f"wrote {len(res['files'])} files to {out_dir} in {time.perf_counter() - t0:.1f} s"
    _finish(con, wrote, runs, diverged)


@main.command(short_help="Rank controllers x trajectories ([compare] table).")
@click.argument("scenario")
@_out_dir_option
@click.option(
    "--figures/--no-figures",
    default=True,
    help="path overlays per trajectory and a bar chart per metric",
)
@_plant_option
@_set_option
@_controllers_option
@_format_option
@_overwrite_option
@click.option(
    "--draws",
    type=click.IntRange(1, 10_000),
    default=1,
    help="K common-random-number draws of [sweep.vary]: means, 95 % intervals, paired "
    "differences (default 1: one run per case)",
)
@_guard
@_instrumented
def compare(scenario, out_dir, figures, plant, sets, controllers, overwrite, draws):
    """Run SCENARIO's controllers x trajectories ([compare] table) and rank them: ranking.md,
    ranking.csv, compare.json, figures and report.html in --out.  Named
    [compare.conditions.NAME] tables (field overrides, e.g. "plant.friction" = 0.3) multiply
    the trajectories; the ranking is then per trajectory and condition, per condition and
    overall (docs/scenario-format.md).

    \b
    Examples:
      smctrack compare realistic --out out/compare
      smctrack compare library --out out/library --no-figures
      smctrack compare mujoco --out out/mujoco    # the MuJoCo study: friction, payload, slope
    """
    from .studies.compare import check_compare_memory, compare_plan
    from .studies.compare_job import compare as run

    con = _console()
    sc = _with_plant(_resolve(scenario, sets, controllers), plant, scenario)
    check_compare_memory(sc, figures)  # before any notice
    if draws > 1:
        from .studies.compare_draws import check_draws

        check_draws(sc, draws)
    for line in _no_effect_notes(sc):
        click.echo(line, err=True)
    _compile_notice(con, sc)
    t0 = time.perf_counter()
    plan = compare_plan(sc)
    with _runs_bar(con, len(plan.cases) * len(plan.controllers) * draws) as progress:
        res = run(sc, out_dir, progress=progress, figures=figures, overwrite=overwrite, draws=draws)
    md = (Path(out_dir) / "ranking.md").read_text()
    overall = md.split("## Overall ranking", 1)[1].split("\n## ", 1)[0].strip()
    conditions = sc.compare is not None and bool(sc.compare.conditions)
    over = "cases (trajectory x condition)" if conditions else "trajectories"
    click.echo(f"Overall ranking (mean rank over {over} x metrics, lower is better)\n")
    click.echo(overall + "\n")
    if draws > 1:  # the overall scores' intervals and the neighbours' paired differences
        stats = md.split("### Overall", 1)[1].split("\n### ", 1)[0].strip()
        click.echo(f"Over {draws} draws (95 % intervals; paired bootstrap)\n\n{stats}\n")
    _parquet_note("ranking.parquet")
    runs = sum(len(row) for row in res["metrics"].values()) * draws
    diverged = sum(res["ranking"]["diverged"].values())
    what = "cases x controllers" if conditions else "trajectories x controllers"
    if draws > 1:  # every diverged draw counts (the exit status), not only all-diverged cases
        rows = [r for row in res["metrics"].values() for r in row.values()]
        diverged = sum(int(r.get("diverged_draws", 0)) for r in rows)
        what += f" x {draws} draws"
    wrote = f"wrote {len(res['files'])} files to {out_dir} in {time.perf_counter() - t0:.1f} s"
    _finish(con, wrote, runs, diverged, f"runs ({what})")


@main.command(
    short_help="Robustness checks of a scenario's gains (period, substeps, noise, plant)."
)
@click.argument("scenario")
@_out_dir_option
@_controllers_option
@click.option(
    "--draws",
    type=click.IntRange(1, 100_000),
    default=None,
    help="draws of [sweep.vary] (default: [sweep] runs, at most 64)",
)
@click.option("--seed", type=click.IntRange(0), default=None, help="default: [sweep] seed")
@click.option(
    "--threshold",
    type=click.FloatRange(0, 10, min_open=True, max_open=True),
    default=0.2,
    show_default=True,
    help="relative change of a metric's mean beyond which it is fragile",
)
@click.option(
    "--mujoco/--no-mujoco", default=None, help="the MuJoCo plant check (default: if installed)"
)
@_set_option
@_overwrite_option
@_guard
def validate(scenario, out_dir, controllers, draws, seed, threshold, mujoco, sets, overwrite):
    """Re-run SCENARIO's gains on draws of [sweep.vary] under perturbations of the evaluation
    (control period +-20 %, substeps x10, measurement noise, the MuJoCo plant) and flag every
    metric that moves by more than --threshold as fragile: validation.md and validation.json in
    --out (docs/tuning.md).

    \b
    Examples:
      smctrack validate out/tune/best.toml --out out/validate
      smctrack validate paper --controller tntsm --draws 16 --out out/validate-paper
    """
    from .studies.robustness import fragile_line
    from .studies.robustness import validate as run

    con = _console()
    sc = _resolve(scenario, sets, controllers)
    t0 = time.perf_counter()
    doc = run(
        sc, out_dir, draws=draws, seed=seed, threshold=threshold, mujoco=mujoco, overwrite=overwrite
    )
    for d in doc["controllers"].values():
        click.echo(
            fragile_line(d)
            or f"{d['controller']}: no metric moves by more than {100 * threshold:g} %"
        )
    con.print(f"wrote {out_dir} in {time.perf_counter() - t0:.1f} s", markup=False, highlight=False)


@main.command(short_help="Animate a saved run or a scenario (GIF, MP4, PNG).")
@click.argument("source")
@click.option(
    "--out",
    "out_file",
    type=click.Path(dir_okay=False, path_type=Path),
    required=True,
    help="FILE.gif or FILE.mp4 (FILE.png with --still)",
)
@click.option(
    "--controller",
    default=None,
    help="label of the controller to simulate when SOURCE is a scenario (default: the first)",
)
@click.option(
    "--trajectory",
    default=None,
    help="with a scenario: run on this [trajectories.NAME] (start pose as in compare) "
    "instead of [reference]",
)
@click.option(
    "--frames",
    type=click.IntRange(2, 5000),
    default=100,
    show_default=True,
    help="number of frames, spread evenly over the run",
)
@click.option(
    "--fps",
    type=click.FloatRange(0, 120, min_open=True),
    default=20.0,
    show_default=True,
    help="frames per second of the animation",
)
@click.option(
    "--dpi",
    type=click.FloatRange(10, 600),
    default=100.0,
    show_default=True,
    help="resolution of the frames in dots per inch (pixels = figure inches x dpi)",
)
@click.option(
    "--still",
    "still_t",
    type=float,
    default=None,
    help="write only the frame at this time [s], as a PNG",
)
@_plant_option
@_set_option
@click.option("--overwrite", is_flag=True, help="replace FILE if it exists already")
@_guard
def animate(
    source, *, out_file, controller, trajectory, frames, fps, dpi, still_t, plant, sets, overwrite
):
    """Animate a run: SOURCE is a saved result (.npz from simulate --signals) or a scenario,
    of which one controller is simulated.  .mp4 needs ffmpeg.  --plant mujoco renders the
    engine's own view (headless OpenGL: MUJOCO_GL=egl or osmesa).

    \b
    Examples:
      smctrack animate paper --out tntsm.gif --controller tntsm
      smctrack animate realistic --out eight.mp4 --trajectory eight --fps 30
      smctrack animate out/paper/signals_ntsm.npz --out ntsm.png --still 10
      smctrack animate mujoco --plant mujoco --out engine.gif   # MuJoCo renders the run
    """
    from .output import animate as anim
    from .output.outdir import OutputError

    con = _console()
    t0 = time.perf_counter()
    anim.check_output(out_file, still=still_t is not None)  # before any simulation
    if os.path.lexists(out_file) and not overwrite:  # (one file, never another's; a link too)
        what = "is a symbolic link" if out_file.is_symlink() else "exists already"
        raise OutputError(f"{out_file}: {what}; use --overwrite to replace it")
    if plant == "mujoco":  # the engine's own view
        _engine_view(source, controller, trajectory, out_file, frames, fps, dpi, still_t, con, sets)
        con.print(f"wrote {out_file} in {time.perf_counter() - t0:.1f} s")
        return
    result, robot = _load_run(source, controller, trajectory, con, plant, sets)
    if still_t is not None:
        path = anim.still(result, out_file, still_t, dpi=dpi, robot=robot)
    else:
        con.print(f"[dim]drawing {frames} frames[/dim]")
        path = anim.animate(result, out_file, frames=frames, fps=fps, dpi=dpi, robot=robot)
    con.print(f"wrote {path} in {time.perf_counter() - t0:.1f} s")


def _engine_view(source, controller, trajectory, out_file, frames, fps, dpi, still_t, con, sets):
    """``animate --plant mujoco``: MuJoCo renders the run (a camera following the robot)."""
    from .output.animate import engine_view

    if Path(source).suffix == ".npz":
        raise ValueError("source: --plant mujoco renders a scenario's run, not a saved result")
    if "mujoco" not in sys.modules:  # headless rendering unless the user chose a backend (set
        os.environ.setdefault("MUJOCO_GL", "egl")  # before the scenario's check imports mujoco)
    setup, _ = _load_setup(source, controller, trajectory, con, "mujoco", sets)
    engine_view(setup, out_file, frames, fps, dpi, still_t, log=con.print)


def _load_run(
    source: str,
    controller: str | None,
    trajectory: str | None,
    con,
    plant: str | None = None,
    sets=(),
):
    """(Result, RobotParams or None) from a saved .npz or by simulating a scenario."""
    from .engine.result import Result

    p = Path(source)
    if p.suffix == ".npz":
        if controller is not None or trajectory is not None or plant is not None or sets:
            raise ValueError(
                "source: --controller, --trajectory, --plant and --set only apply when SOURCE "
                "is a scenario"
            )
        if not p.is_file():
            raise ValueError(f"{p}: no such file")
        return Result.load(p), None  # ResultFileError: "FILE: not a saved smctrack result: ..."
    from .engine.simulate import simulate

    setup, robot = _load_setup(source, controller, trajectory, con, plant, sets)
    return simulate(setup), robot


def _load_setup(source: str, controller: str | None, trajectory: str | None, con, plant, sets=()):
    """(Setup, nominal RobotParams) of one controller of the scenario ``source``, on
    ``trajectory`` when given."""
    from .studies.compare import single_setup

    sc = _with_plant(_resolve(source, sets), plant, source)
    _compile_notice(con, sc)
    setup = single_setup(sc, controller, trajectory)
    con.print(f"[dim]simulating {setup.label} (h = {setup.period:g} s)[/dim]")
    return setup, sc.robot


@main.command(short_help="Monte-Carlo sweep over a scenario's [sweep.vary] table.")
@click.argument("scenario")
@click.option(
    "--runs",
    type=click.IntRange(1, 10_000_000),
    default=None,
    help="number of runs (default: the scenario's sweep.runs)",
)
@click.option(
    "--seed",
    type=click.IntRange(0),
    default=None,
    help="root seed (default: the scenario's sweep.seed)",
)
@_out_dir_option
@click.option(
    "--chunk-size",
    type=click.IntRange(1, 100_000),
    default=256,
    show_default=True,
    help="runs per chunk file",
)
@click.option(
    "--resume",
    is_flag=True,
    help="keep the finished (verified) chunks of an interrupted run of the same sweep",
)
@_format_option
@_overwrite_option
@click.option("--scheduler", default=None, help="Dask distributed scheduler address")
@click.option(
    "--scheduler-timeout",
    type=click.FloatRange(0, 3600, min_open=True),
    default=10.0,
    show_default=True,
    help="seconds to wait for the Dask scheduler to answer and for a worker to join (also "
    "mid-sweep: with no worker for this long the sweep gives up, --resume continues it)",
)
@click.option(
    "--fail-on",
    type=click.FloatRange(0, 1),
    default=1.0,
    show_default=True,
    help=f"exit with status {DIVERGED_EXIT} when at least this fraction of the runs (run x "
    "controller) diverged: 0 = any diverged run, 1 = all of them",
)
@click.option("--figures/--no-figures", default=True, help="distribution and worst-run plots")
@_plant_option
@_precision_option("sweep")
@_set_option
@_controllers_option
@_guard
@_instrumented
def sweep(
    scenario,
    *,
    runs,
    seed,
    out_dir,
    chunk_size,
    resume,
    overwrite,
    scheduler,
    scheduler_timeout,
    fail_on,
    figures,
    plant,
    precision,
    sets,
    controllers,
):
    """Monte-Carlo sweep over the distributions of SCENARIO's [sweep.vary] table: runs.csv,
    summary.md, summary.json and figures in --out, streamed in chunks (--resume continues).

    \b
    Examples:
      smctrack sweep paper --runs 200 --out out/sweep
      smctrack sweep realistic --runs 10000 --seed 7 --out out/big
      smctrack sweep realistic --runs 10000 --seed 7 --out out/big --resume
    """
    from .output.outdir import output_folder
    from .studies.sweep import (
        SweepPlan,
        check_resume,
        check_sweep_memory,
        connect_scheduler,
        run_sweep,
        summary_markdown,
    )

    sc = _with_options(_resolve(scenario, sets, controllers), scenario, plant, "sweep", precision)
    plan = SweepPlan.from_scenario(sc, runs, seed, chunk_size, source=str(scenario))
    check_sweep_memory(plan, local=scheduler is None)  # before any notice or connection
    for line in _no_effect_notes(sc):
        click.echo(line, err=True)
    con = _console()
    processes = 1
    if scheduler is None:  # a cluster's workers compile on their own
        from .studies.precompile import compile_processes

        processes = compile_processes()
    t0 = time.perf_counter()
    # the cluster first: an address that does not answer is bad input, found before --out
    client = None if scheduler is None else connect_scheduler(scheduler, scheduler_timeout)
    try:
        if resume:  # another sweep in --out: name what differs, before the folder is touched
            check_resume(plan, out_dir)
        if scheduler is None:  # (after a refusal of --resume: nothing will compile then)
            _compile_notice(con, sc, batch=True, processes=processes, loop=figures)
        with (
            output_folder(out_dir, "sweep", plan.fingerprint, overwrite=overwrite, resume=resume),
            _precompiled(con, plan.scenario, scheduler is None, figures, processes),
            _sweep_bar(con, plan.runs, t0) as progress,
        ):
            summary = run_sweep(
                plan,
                out_dir,
                resume=resume,
                scheduler=client,
                progress=progress,
                scheduler_timeout=scheduler_timeout,
                interrupted=_signal_fired,
            )
            if figures:
                from .engine.profiling import phase

                with phase("figures"):
                    _sweep_figures(plan, summary, Path(out_dir))
    finally:
        if client is not None:
            from .studies.sweep import close_client

            close_client(client, scheduler_timeout)
    click.echo(summary_markdown(summary))
    if resume:
        con.print(_kept_note(summary))
    _parquet_note("runs.parquet")
    counts = [e["status"] for e in summary["controllers"].values()]
    runs = sum(sum(c.values()) for c in counts)
    diverged = sum(c["diverged"] for c in counts)
    fail = diverged > 0 and diverged >= fail_on * runs
    noun = f"runs ({plan.runs} draws x {len(counts)} controller{'s' * (len(counts) > 1)})"
    wrote = f"wrote {out_dir} in {time.perf_counter() - t0:.1f} s"
    _finish(con, wrote, runs, diverged, noun, fail, share=True)


@main.command(short_help="Tune a controller's gains on Monte-Carlo draws (Optuna).")
@click.argument("scenario")
@click.option("--controller", "controllers", multiple=True, help="label to tune (repeatable)")
@click.option("--all", "all_", is_flag=True, help="tune every controller, then compare them")
@click.option("--trials", type=click.IntRange(1, 1_000_000), required=True, help="trials in all")
@_out_dir_option
@click.option(
    "--draws", type=click.IntRange(1, 100_000), default=None, help="K (default: tune.draws)"
)
@click.option("--seed", type=click.IntRange(0), default=None, help="default: tune.seed")
@click.option(
    "--sampler",
    type=click.Choice(["tpe", "cmaes", "random"]),
    default="tpe",
    show_default=True,
    help="Optuna sampler (seeded by --seed)",
)
@click.option("--storage", default=None, help="Optuna RDB URL (default: sqlite OUT/study.db)")
@click.option("--resume", is_flag=True, help="continue the study in --out (or --storage)")
@click.option(
    "--workers",
    type=click.IntRange(1, 256),
    default=1,
    show_default=True,
    help="trials evaluated in parallel (threads) on the one study",
)
@click.option("--figures/--no-figures", default=True, help="history, importance, Pareto plots")
@click.option(
    "--robust",
    is_flag=True,
    help="score each trial over its draws under the robustness perturbations too "
    "([tune] robust = true; docs/tuning.md)",
)
@click.option(
    "--kinematic",
    type=click.Choice(["fixed", "shared", "joint"]),
    default=None,
    help="the kinematic loop's k1, k2, adaptation_gain: kept (fixed), tuned once for every law "
    "(shared) or with each law's gains (joint); default: [tune] kinematic, else fixed",
)
@_format_option
@_overwrite_option
@_precision_option("tune")
@_set_option
@_guard
def tune(scenario, controllers, all_, out_dir, precision, sets, robust, kinematic, **options):
    """Tune the gains of a controller of SCENARIO with Optuna: each trial runs the same
    --draws draws of [sweep.vary] in one batch call and is scored by the [tune.objective]
    risk measure.  best.toml, trials.csv, validation.md, figures and study.db in --out.

    \b
    Examples:
      smctrack tune paper --controller tntsm --trials 200 --out out/tune
      smctrack tune paper --controller tntsm --trials 400 --out out/tune --resume
      smctrack tune realistic --all --trials 100 --draws 32 --out out/tune-all

    (``options``: the click options that are :class:`~smctrack.studies.tune.TuneOptions`'
    fields, by name.)
    """
    from .studies.tune import (
        ALL_AND_CONTROLLER,
        NoScoredTrial,
        TuneOptions,
        TuneSpec,
        run_tune,
        score_words,
        search_space,
        tunable_labels,
    )

    sc = _with_precision(_resolve(scenario, sets), "tune", precision, scenario)
    if robust:  # (the robustness checks' perturbations as extra draws, studies.robustness)
        sc = sc.with_changes(f"{scenario} (with --robust)", tune={"robust": True})
    if kinematic is not None:  # ("fixed" is the unset field: the scenario text of today's tune)
        mode = None if kinematic == "fixed" else kinematic
        sc = sc.with_changes(f"{scenario} (with --kinematic)", tune={"kinematic": mode})
    if all_ and controllers:
        raise ValueError(ALL_AND_CONTROLLER)
    if not all_ and not controllers:
        raise ValueError("--controller: missing; name the controller to tune (or --all)")
    labels = (
        tunable_labels(sc)
        if all_
        else list(dict.fromkeys(sc.controller_label(c, "--controller") for c in controllers))
    )
    for label in labels:
        search_space(sc, label)  # bad input before anything is printed or written
    opts = TuneOptions(labels, compare=all_, **options)
    # the batch kernels of the tuned controllers (the others run only in --all's compare)
    tuned_only = sc.model_copy(update={"controllers": {k: sc.controllers[k] for k in labels}})
    con = _console()
    t0 = time.perf_counter()
    started: set[str] = set()
    spec = sc.tune or TuneSpec()
    k = spec.draws if opts.draws is None else opts.draws

    def progress(label, done, total):
        if label not in started:  # what the score is, once per controller
            started.add(label)
            had = f"; {done} of them in the study already" if done else ""
            names = ", ".join(spec.objective.names)
            words = score_words(spec.objective, k)
            what = f"scores ({names})" if len(spec.objective.names) > 1 else names
            con.print(f"[dim]{label}: {total} trials{had}; {what} = {words}[/dim]")

    def on_trial(label, t):
        con.print(_trial_line(label, t))

    try:
        try:
            doc = run_tune(
                sc,
                out_dir,
                opts,
                progress=progress,
                on_start=lambda: _compile_notice(con, tuned_only, batch=True),
                on_trial=on_trial,
                on_estimate=click.echo,  # (the MuJoCo plant: the estimated wall time)
            )
        except Exception:  # an error after a signal is the signal's (_SignalLatch.fired)
            _check_signals()
            raise
    except KeyboardInterrupt as exc:
        exc.tune_interrupted = True  # type: ignore[attr-defined]
        raise
    except NoScoredTrial as exc:  # the study ran; every trial failed (the folder: INCOMPLETE)
        _fail([str(exc)], code=DIVERGED_EXIT)
    held = spec.validation_draws
    loop = {"kinematic-loop": doc["kinematic_loop"]} if "kinematic_loop" in doc else {}
    for label, d in {**loop, **doc["controllers"]}.items():  # (shared: the loop's study first)
        v = d["validation"]
        names = ", ".join(spec.objective.names)
        click.echo(
            f"{label}: best trial {d['best_trials'][0]}; held-out {names} "
            f"{', '.join(f'{x:.4g}' for x in v['tuned'][0]['values'])} (untuned "
            f"{', '.join(f'{x:.4g}' for x in v['untuned']['values'])}): "
            f"{score_words(spec.objective, held, fresh=True)}"
            + (" (the mean over the tuned laws at their scenario gains)" if label in loop else "")
        )
        if "validation_reduced" in d:  # (a MuJoCo tune: held out on the reduced plant too)
            r = d["validation_reduced"]
            click.echo(
                f"{label}: on the reduced plant: held-out {names} "
                f"{', '.join(f'{x:.4g}' for x in r['tuned'][0]['values'])} (untuned "
                f"{', '.join(f'{x:.4g}' for x in r['untuned']['values'])}, its own baseline: "
                "scaled by its untuned run on these draws)"
            )
        if d.get("fragile"):  # (robustness checks of the held-out draws, validation.md)
            click.echo(d["fragile"])
    _parquet_note("trials.parquet")
    states = [d["trial_states"] for d in [*loop.values(), *doc["controllers"].values()]]
    n = len(doc["controllers"])
    if loop:  # (shared: the loop's study and the laws')
        noun = f"trials ({n} controller{'s' if n > 1 else ''} and the shared kinematic loop)"
    else:
        noun = "trials" + (f" ({n} controllers)" if n > 1 else "")
    _finish(
        con,
        f"wrote {out_dir} in {time.perf_counter() - t0:.1f} s",
        sum(sum(s.values()) for s in states),
        sum(s.get("FAIL", 0) for s in states),
        noun,
        fail=False,  # (a failed trial is a finding of the study; exit 3: every trial failed)
    )


@main.command(short_help="Identify the robot's reduced model from a log (robot.toml).")
@click.argument("log", metavar="LOG.csv")
@_out_dir_option
@click.option(
    "--robot",
    default=None,
    metavar="FILE|NAME",
    help="the robot's geometry (b, r; d unless the log has the pose) and the prior: a "
    "robot.toml, a scenario file or a built-in name (default: the standard robot)",
)
@click.option(
    "--holdout",
    type=click.FloatRange(0, 0.9),
    default=0.2,
    show_default=True,
    help="fraction of the log, at its end, kept out of the fit for the prediction check",
)
@click.option(
    "--segment",
    type=click.FloatRange(0.01, 3600),
    default=2.0,
    show_default=True,
    help="seconds over which the velocities are integrated from a free start value",
)
@click.option("--figures/--no-figures", default=True, help="held-out prediction and residuals")
@_format_option
@_overwrite_option
@_guard
def identify(log, out_dir, robot, holdout, segment, figures, overwrite):
    """Fit the reduced model's base parameters (mbar, Ibar, m_c d) to LOG.csv (time, wheel
    torques, wheel speeds or angles, optionally the pose; columns named with units,
    docs/identify.md): robot.toml (a [robot] table a scenario includes with [robot] include),
    identify.md, identify.json and figures in --out.

    \b
    Examples:
      smctrack identify log.csv --out out/id --robot paper
      smctrack excite paper --out out/ex --simulate && smctrack identify out/ex/log.csv --out out/id
    """
    from .studies.identify import BASE_PARAMETERS
    from .studies.identify import identify as run

    con = _console()
    t0 = time.perf_counter()
    ident = run(log, out_dir, robot, holdout, segment, figures, overwrite)
    lo = ident.interval()
    for i, (_, name, unit) in enumerate(BASE_PARAMETERS):
        click.echo(
            f"{name:>6} = {ident.theta[i]:.6g} {unit}  (se {ident.se[i]:.3g}, 95 % "
            f"[{lo[i, 0]:.6g}, {lo[i, 1]:.6g}])"
        )
    if ident.holdout:
        h = ident.holdout["identified"]
        click.echo(
            f"held-out RMS error: u {h['rms_u']:.3g} m/s, w {h['rms_w']:.3g} rad/s "
            f"(prior: {ident.holdout['prior']['rms_u']:.3g}, {ident.holdout['prior']['rms_w']:.3g})"
        )
    for note in ident.notes:
        click.echo(f"note: {note}", err=True)
    con.print(f"wrote {out_dir} in {time.perf_counter() - t0:.1f} s")


@main.command(short_help="Design an exciting torque profile for identify (and log it).")
@click.argument("scenario", default="paper")
@_out_dir_option
@click.option(
    "--duration",
    type=click.FloatRange(1, 3600),
    default=60.0,
    show_default=True,
    help="length of the profile [s]",
)
@click.option(
    "--torque-limit",
    type=click.FloatRange(0, 1e4, min_open=True),
    default=None,
    help="largest wheel torque [N m] (default: the scenario's control.torque_limit, else 10)",
)
@click.option(
    "--speed-limit",
    type=click.FloatRange(0, 100, min_open=True),
    default=0.5,
    show_default=True,
    help="largest forward speed |u| [m/s]",
)
@click.option(
    "--turn-limit",
    type=click.FloatRange(0, 100, min_open=True),
    default=1.0,
    show_default=True,
    help="largest turn rate |w| [rad/s]",
)
@click.option(
    "--space",
    type=click.FloatRange(0, 1e4, min_open=True),
    default=3.0,
    show_default=True,
    help="largest distance from the start [m]",
)
@click.option(
    "--bandwidth",
    type=click.FloatRange(0, 100, min_open=True),
    default=1.0,
    show_default=True,
    help="highest frequency of the multisines [Hz]",
)
@click.option(
    "--noise",
    type=click.FloatRange(0, 100),
    default=0.05,
    show_default=True,
    help="wheel-speed noise std [rad/s]: of the expected covariance and of --simulate's log",
)
@click.option(
    "--seed",
    type=click.IntRange(0),
    default=0,
    show_default=True,
    help="seed of the phases and of the log's noise",
)
@click.option(
    "--simulate",
    is_flag=True,
    help="also play the profile open loop on the scenario's true plant and write log.csv",
)
@_plant_option
@click.option("--figures/--no-figures", default=True, help="the profile and its motion")
@_format_option
@_overwrite_option
@_guard
def excite(
    scenario,
    *,
    out_dir,
    duration,
    torque_limit,
    speed_limit,
    turn_limit,
    space,
    bandwidth,
    noise,
    seed,
    simulate,
    plant,
    figures,
    overwrite,
):
    """Design a persistently exciting wheel-torque profile for SCENARIO's robot (the design
    model: its nominal [robot]; sampled at its control period) within the limits, with the
    parameter covariance identify would report: excitation.csv (t, tau_r, tau_l, to play on
    the robot), excite.md, excite.json and excitation.png in --out.  --simulate also writes
    log.csv, the profile played on the scenario's true plant (robot x uncertainty; --plant
    mujoco: on MuJoCo).

    \b
    Examples:
      smctrack excite paper --out out/ex --torque-limit 5
      smctrack excite mujoco --out out/ex --simulate     # log.csv from the MuJoCo plant
    """
    from .studies.excite import ExciteSpec, run_excite

    con = _console()
    t0 = time.perf_counter()
    sc = _with_plant(_resolve(scenario), plant, scenario)
    limit = torque_limit or sc.control.torque_limit or 10.0
    spec = ExciteSpec(
        duration=duration,
        torque_limit=limit,
        speed_limit=speed_limit,
        turn_limit=turn_limit,
        space=space,
        bandwidth=bandwidth,
        noise=noise,
        seed=seed,
        sample=sc.control.period,
    )
    exc, doc = run_excite(spec, sc, out_dir, simulate, figures, overwrite)
    click.echo(
        f"expected standard errors of a fit to a log of this profile (wheel-speed noise "
        f"{noise:g} rad/s, excite.md):"
    )
    for q in doc["expected"]["parameters"].values():
        click.echo(
            f"{q['name']:>6}: expected se {q['se']:.3g} {q['unit']} "
            f"({100 * q['relative_se']:.2g} %)"
        )
    p = exc.peaks
    click.echo(
        f"peaks: torque {p['torque']:.3g} N m, u {p['u']:.3g} m/s, w {p['w']:.3g} rad/s, "
        f"distance {p['distance']:.3g} m"
    )
    con.print(f"wrote {out_dir} in {time.perf_counter() - t0:.1f} s")


def _trial_line(label: str, t) -> str:
    """One line of tune's progress per finished trial (a :class:`~smctrack.studies.tune.
    TrialNote`): its score, or FAILED and why; the best so far."""

    from rich.markup import escape

    def fmt(values) -> str:
        return ", ".join(f"{x:.4g}" for x in values)

    head = escape(f"{label}: trial {t.number} ({t.done}/{t.total})")
    if t.values is None:  # (a reason may quote brackets: "invalid gains {...}: [type=...]")
        what = f"[yellow]FAILED[/yellow] ({escape(t.fail_reason or 'no reason recorded')})"
    else:
        what = f"score{'s' if len(t.values) > 1 else ''} {fmt(t.values)}"
    if t.best_number is not None:
        new = " (this one)" if t.best_number == t.number else f" (trial {t.best_number})"
        what += f"; best {fmt(t.best_values)}{new}"
    elif t.front:
        what += f"; Pareto front: {t.front} trial{'s' if t.front > 1 else ''}"
    return f"[dim]{head}:[/dim] {what}"


@contextlib.contextmanager
def _precompiled(con, scenario, enabled: bool, loop: bool, processes: int):
    """Compile the batch kernels of ``scenario`` (and with ``loop`` the closed loop of the
    figures) in ``processes`` parallel processes first, when they are not cached
    (:func:`smctrack.studies.precompile.precompile`)."""
    if enabled:
        from .engine.profiling import phase
        from .studies.precompile import precompile

        with phase("compile, other processes"):  # (this process's share: "compile")
            precompile(
                scenario, True, loop, lambda: _compiling_status_line(con), processes=processes
            )
    yield


def _bar_columns(name: str, rate: str | None = None, after: str | None = None) -> tuple:
    """The columns of a command's rich progress bar: its name, the bar, done / total, ``rate``
    (a text column), elapsed and remaining time, then ``after``."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return (
        TextColumn(name),
        BarColumn(),
        MofNCompleteColumn(),
        *([TextColumn(rate)] if rate else []),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        *([TextColumn(after)] if after else []),
    )


@contextlib.contextmanager
def _sweep_bar(con, runs: int, t0: float):
    """A progress bar of the sweep's runs (with runs/s since ``t0`` over the runs this call
    computes); yields the ``progress(done, total)`` callback for :func:`run_sweep`."""
    from rich.progress import Progress

    with Progress(*_bar_columns("sweep", "{task.fields[rate]} runs/s"), console=con) as bar:
        task = bar.add_task("sweep", total=runs, rate="-")
        start: dict[str, int] = {}

        def progress(done, total):
            _check_signals()  # a Ctrl-C that Python dropped ends the sweep here
            start.setdefault("done", done)
            dt = time.perf_counter() - t0
            rate = (done - start["done"]) / dt if dt > 0 and done > start["done"] else 0.0
            bar.update(task, completed=done, rate=f"{rate:.0f}" if rate else "-")

        yield progress


@contextlib.contextmanager
def _runs_bar(con, runs: int):
    """A progress bar of compare's ``runs`` simulations (controllers x cases), the step in hand
    beside it; yields the ``progress(message)`` callback of :func:`~smctrack.studies.compare.
    compare`, each of whose runs starts with a message "simulating ..."."""
    from rich.markup import escape
    from rich.progress import Progress

    columns = _bar_columns("compare", after="[dim]{task.fields[step]}[/dim]")
    with Progress(*columns, console=con) as bar:
        task = bar.add_task("compare", total=runs, step="")
        started = [0]

        def progress(message: str) -> None:
            _check_signals()  # (as _progress_line: a dropped Ctrl-C ends the job here)
            step = escape(message.removeprefix("simulating "))
            if message.startswith("simulating "):
                bar.update(task, completed=started[0], step=step)
                started[0] += 1
            else:  # a reference robot, the figures: no run
                bar.update(task, completed=min(started[0], runs), step=step)

        yield progress
        bar.update(task, completed=runs, step="")


def _sweep_figures(plan, summary: dict, out_dir: Path) -> None:
    """The distribution figures of runs.csv and each controller's worst run."""
    from .output.plots import sweep_figures
    from .studies.sweep import read_columns, worst_run_results

    sweep_figures(
        read_columns(out_dir / "runs.csv"), worst_run_results(plan, summary["worst"]), out_dir
    )


def _kept_note(summary: dict) -> str:
    """How many chunks a resumed sweep kept (and recomputed)."""
    redone = summary["recomputed_chunks"]
    return f"kept {summary['kept_chunks']} of {summary['chunks']} chunks" + (
        f" ({redone} incomplete or damaged, recomputed)" if redone else ""
    )


if __name__ == "__main__":  # pragma: no cover  (python -m smctrack.cli: as the command)
    from smctrack.signals import run

    run(lambda: main(prog_name="smctrack"))
