"""Output folders: the lock, ownership, --overwrite, the INCOMPLETE marker, confinement, signals."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner

from smctrack.cli import main
from smctrack.output.io import atomic_write_text
from smctrack.output.outdir import (
    MANIFEST_NAME,
    MARKER_NAME,
    OutputBusy,
    OutputNotEmpty,
    UnsafePath,
    output_folder,
)

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _errors(res):
    return [ln for ln in res.output.splitlines() if ln.startswith("error: ")]


def _env():
    return {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _manifest(out: Path) -> dict:
    return json.loads((out / MANIFEST_NAME).read_text())


# -- ownership and --overwrite ----------------------------------------------------------------


def test_simulate_refuses_another_jobs_folder_and_overwrite_removes_only_its_files(short, tmp_path):
    out = tmp_path / "o"
    assert _run("simulate", short, "--out", out).exit_code == 0
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs and not (out / MARKER_NAME).exists()
    m = _manifest(out)
    assert m["complete"] and m["command"] == "simulate" and set(pngs) < set(m["files"])
    (out / "my_notes.txt").write_text("mine")
    # another job (no figures this time) into the same folder: refused, nothing touched
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert res.exit_code == 2
    assert _errors(res) == [
        f"error: {out}: holds 1 file(s) smctrack did not write (e.g. "
        "my_notes.txt); use --overwrite to write into it anyway or choose "
        "another --out"
    ]
    assert sorted(p.name for p in out.glob("*.png")) == pngs
    (out / "my_notes.txt").unlink()
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert res.exit_code == 2 and "the outputs of another `smctrack simulate` job" in res.output
    (out / "my_notes.txt").write_text("mine")
    res = _run("simulate", short, "--out", out, "--no-figures", "--overwrite")
    assert res.exit_code == 0, res.output
    assert not list(out.glob("*.png"))  # the old job's figures are gone ...
    assert (out / "my_notes.txt").read_text() == "mine"  # ... and what it did not write stays
    assert _manifest(out)["files"] == ["metrics.json"]


def test_rerun_of_the_same_job_is_allowed(short, tmp_path):
    out = tmp_path / "o"
    for _ in range(2):
        res = _run("simulate", short, "--out", out, "--no-figures")
        assert res.exit_code == 0, res.output
    assert _manifest(out)["files"] == ["metrics.json"]


def test_compare_into_a_simulate_folder_is_refused(short, tmp_path):
    out = tmp_path / "o"
    assert _run("simulate", short, "--out", out, "--no-figures").exit_code == 0
    res = _run("compare", short, "--out", out, "--no-figures")
    assert res.exit_code == 2
    assert "another `smctrack simulate` job" in _errors(res)[0]


def test_sweep_never_deletes_another_sweeps_chunks(sweep_file, tmp_path):
    out = tmp_path / "s"
    assert _run("sweep", sweep_file, "--out", out, "--no-figures").exit_code == 0
    chunks = {p.name: p.read_bytes() for p in (out / "chunks").iterdir()}
    runs = (out / "runs.csv").read_bytes()
    for extra in ([], ["--resume"]):
        res = _run("sweep", sweep_file, "--out", out, "--seed", 5, "--no-figures", *extra)
        assert res.exit_code == 2, res.output
        want = "another `smctrack sweep` job"
        if extra:
            want = "another sweep: --seed or [sweep] seed: "
        assert want in _errors(res)[0]
        assert {p.name: p.read_bytes() for p in (out / "chunks").iterdir()} == chunks
        assert (out / "runs.csv").read_bytes() == runs
    res = _run("sweep", sweep_file, "--out", out, "--seed", 5, "--no-figures", "--overwrite")
    assert res.exit_code == 0, res.output
    assert (out / "runs.csv").read_bytes() != runs
    assert _manifest(out)["complete"]


# -- the lock -----------------------------------------------------------------------------------


def test_second_writer_gets_the_holders_pid(short, tmp_path):
    out = tmp_path / "o"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
        import sys, time
        from smctrack.output.outdir import output_folder
        with output_folder({str(out)!r}, "sweep", "job"):
            print("locked", flush=True)
            time.sleep(60)
        """),
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        res = _run("simulate", short, "--out", out, "--no-figures")
        assert res.exit_code == 2
        assert _errors(res) == [
            f"error: {out}: in use by another smctrack command (pid "
            f"{holder.pid}, smctrack sweep); wait for it to finish or choose "
            "another --out"
        ]
        with pytest.raises(OutputBusy), output_folder(out, "simulate", "x"):
            pass
    finally:
        holder.kill()
        holder.wait()
    # the holder died: its lock went with it, and its (empty) job left nothing to protect
    assert _run("simulate", short, "--out", out, "--no-figures").exit_code == 0


# -- completeness ---------------------------------------------------------------------------


def test_interrupted_reproduce_is_marked_incomplete(short, tmp_path, monkeypatch):
    from smctrack.output import report

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "study_html", boom)  # the last file of the study
    out = tmp_path / "r"
    res = _run("reproduce", "--scenario", short, "--out", out, "--no-sensitivity")
    assert res.exit_code == 130
    assert "interrupted: the output folder is marked INCOMPLETE" in res.output
    assert (out / MARKER_NAME).is_file() and "has not finished" in (out / MARKER_NAME).read_text()
    m = _manifest(out)
    assert not m["complete"] and "table.md" in m["files"] and "report.html" not in m["files"]
    monkeypatch.undo()
    # the same job again completes the folder and removes the marker
    res = _run("reproduce", "--scenario", short, "--out", out, "--no-sensitivity")
    assert res.exit_code == 0, res.output
    assert not (out / MARKER_NAME).exists() and _manifest(out)["complete"]


def test_an_interrupt_before_any_output_says_nothing_was_written(short, tmp_path, monkeypatch):
    """Ctrl-C before the job wrote a file (e.g. while a sweep's kernels compile in other
    processes): the folder this call made is gone, so the line must not say it is marked
    INCOMPLETE."""
    from smctrack.studies import reproduce

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(reproduce, "run_scenario", boom)
    out = tmp_path / "new"
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert res.exit_code == 130
    assert "interrupted: nothing was written to the output folder; rerun the command" in (
        res.output
    )
    assert "INCOMPLETE" not in res.output and not out.exists()


def test_failure_before_any_output_leaves_no_folder(tmp_path):
    out = tmp_path / "new" / "o"
    with pytest.raises(RuntimeError), output_folder(out, "simulate", "j"):
        raise RuntimeError
    assert not out.exists()


def test_killed_job_files_stay_known(tmp_path):
    """A SIGKILLed job cannot write its manifest; its journal still names its files."""
    out = tmp_path / "k"
    code = textwrap.dedent(f"""
        import os
        from smctrack.output.io import atomic_write_text
        from smctrack.output.outdir import output_folder
        with output_folder({str(out)!r}, "sweep", "J1") as o:
            atomic_write_text({str(out / "chunks" / "c0.csv")!r}, "x")
            o.intend(o.path("runs.csv"))  # a write cut between its temp file and the rename
            open({str(out / ".runs.csv.abcd1234.tmp")!r}, "w").write("half")
            os.kill(os.getpid(), 9)
        """)
    proc = subprocess.run([sys.executable, "-c", code], env=_env(), check=False)
    assert proc.returncode == -9
    assert (out / MARKER_NAME).is_file()
    with (
        pytest.raises(OutputNotEmpty, match="another `smctrack sweep` job"),
        output_folder(out, "sweep", "J2"),
    ):
        pass
    with output_folder(out, "sweep", "J1", resume=True) as o:
        assert o.kept == ["chunks/c0.csv"]
    assert not list(out.glob("*.tmp"))  # debris of the killed write removed
    assert _manifest(out)["files"] == ["chunks/c0.csv"]


# -- confinement ----------------------------------------------------------------------------


def test_writes_outside_the_open_folder_are_refused(tmp_path):
    out = tmp_path / "o"
    (tmp_path / "elsewhere").mkdir()
    (out / "link").parent.mkdir()
    (out / "link").symlink_to(tmp_path / "elsewhere")
    with output_folder(out, "simulate", "j", overwrite=True):
        for bad in (
            out / ".." / "victim",
            tmp_path / "victim",
            out / "link" / "x",
            out / MANIFEST_NAME,
            out,
        ):
            with pytest.raises(UnsafePath):
                atomic_write_text(bad, "x")
        atomic_write_text(out / "sub" / "ok.txt", "fine")
    assert not (tmp_path / "victim").exists() and not list((tmp_path / "elsewhere").iterdir())
    assert "sub/ok.txt" in _manifest(out)["files"]


def test_npz_result_save_outside_the_folder_is_refused(paper, tmp_path):
    from smctrack import simulate

    r = simulate(paper.with_changes(final_time=0.05).setups(["ntsm"])[0])
    with output_folder(tmp_path / "o", "simulate", "j"), pytest.raises(UnsafePath):
        r.save(tmp_path / "o" / ".." / "x.npz")
    assert not (tmp_path / "x.npz").exists()


# -- signals ------------------------------------------------------------------------------------


def _command(args, hook: str = "", env=None) -> subprocess.CompletedProcess:
    """``smctrack ARGS`` through the command's entry point (:mod:`smctrack.__main__`, its
    signal handler installed first) in a fresh process, after running the Python code ``hook``
    there (which patches the code path under test, e.g. to send the process a real signal from
    inside it: deterministic, where a timer in the test races the job)."""
    code = textwrap.dedent(hook) + textwrap.dedent(f"""
        import sys
        from smctrack.__main__ import main as _entry
        sys.argv = ["smctrack", *{[str(a) for a in args]!r}]
        _entry()
        """)
    return subprocess.run(
        [sys.executable, "-c", code], env=env or _env(), capture_output=True, text=True
    )


def _signal_after_chunk(n: int, sig: int) -> str:
    """A hook for :func:`_command`: the process sends itself ``sig`` as the sweep's chunk ``n``
    (counting from 1) is written."""
    return f"""
        import os, smctrack.studies.sweep as sw
        _real, _n = sw.compute_chunk, [0]
        def _chunk(plan, c):
            _n[0] += 1
            rows = _real(plan, c)
            if _n[0] == {n}:
                os.kill(os.getpid(), {int(sig)})
            return rows
        sw.compute_chunk = _chunk
        """


@pytest.mark.parametrize(
    "sig,code,word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_signal_exit_codes_and_sweep_note(sweep_file, tmp_path, sig, code, word):
    """A real signal to the process, sent from inside the sweep as its third chunk is
    computed: the sweep keeps the two chunks before it, says so, and --resume finishes."""
    out = tmp_path / "s"
    args = ["sweep", sweep_file, "--out", out, "--runs", 40, "--chunk-size", 4, "--no-figures"]
    proc = _command(args, _signal_after_chunk(3, sig))
    err = proc.stderr
    assert proc.returncode == code, err
    last = err.strip().splitlines()[-1]
    assert last == f"{word}: kept 2 of 10 chunks; rerun with --resume to finish", last
    assert len(list(out.glob("chunks/chunk_*.json"))) == 2
    assert (out / MARKER_NAME).is_file() and "Traceback" not in err
    res = _run(*args, "--resume")
    assert res.exit_code == 0, res.output
    assert "kept 2 of 10 chunks" in res.output
    assert not (out / MARKER_NAME).exists()


@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_a_ctrl_c_that_python_drops_still_ends_the_sweep(sweep_file, tmp_path, monkeypatch):
    """Python drops an exception raised in a ``__del__`` ("Exception ignored in ..."): a Ctrl-C
    whose KeyboardInterrupt was raised there let a sweep run to its end with exit status 0 (seen
    once in a test run); the command's handler remembers the signal and the sweep ends at the
    next chunk, and Python's "Exception ignored" report of it is kept quiet (a warning turned
    into an error here)."""
    import smctrack.studies.sweep as sw

    real, calls = sw.compute_chunk, []

    class Dropped:  # the handler's KeyboardInterrupt is raised here, and Python drops it
        def __del__(self):
            signal.raise_signal(signal.SIGINT)

    def chunk(plan, c):
        calls.append(len(c))
        if len(calls) == 2:
            Dropped()
        return real(plan, c)

    monkeypatch.setattr(sw, "compute_chunk", chunk)
    out = tmp_path / "s"
    res = _run("sweep", sweep_file, "--out", out, "--runs", 40, "--chunk-size", 4, "--no-figures")
    assert res.exit_code == 130, res.output
    assert "interrupted: kept 2 of 10 chunks; rerun with --resume to finish" in res.output
    assert len(calls) == 2 and (out / MARKER_NAME).is_file()


def _swallowed_signal_then_numba_error(sig):
    """What a signal landing in numba's compile callbacks does (seen 1 in 14 Ctrl-Cs of a cold
    `simulate paper`): the handler runs and its exception is swallowed inside a ctypes callback,
    then numba's cache save fails with ``RuntimeError: no compiled object yet``."""
    try:
        signal.raise_signal(sig)
    except KeyboardInterrupt:
        pass
    raise RuntimeError("no compiled object yet for <Library '_substep' at 0x7feb4a46bbd0>")


@pytest.mark.parametrize(
    "sig,code,word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_an_error_after_a_signal_ends_as_the_interrupt(
    short, tmp_path, monkeypatch, sig, code, word
):
    from smctrack.studies import reproduce

    monkeypatch.setattr(
        reproduce, "run_scenario", lambda *a, **k: _swallowed_signal_then_numba_error(sig)
    )
    out = tmp_path / "new"
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert res.exit_code == code, (res.output, res.exception)
    assert res.output.strip().splitlines()[-1] == (
        f"{word}: nothing was written to the output folder; rerun the command"
    )
    assert not out.exists() and "RuntimeError" not in res.output
    monkeypatch.undo()
    assert _run("simulate", short, "--out", out, "--no-figures").exit_code == 0


def test_an_error_after_a_signal_ends_the_sweep_as_the_interrupt(sweep_file, tmp_path, monkeypatch):
    """The sweep keeps its finished chunks and says so, as for any other Ctrl-C."""
    import smctrack.studies.sweep as sw

    real, calls = sw.compute_chunk, []

    def chunk(plan, c):
        calls.append(len(c))
        if len(calls) == 2:
            _swallowed_signal_then_numba_error(signal.SIGINT)
        return real(plan, c)

    monkeypatch.setattr(sw, "compute_chunk", chunk)
    out = tmp_path / "s"
    args = ("sweep", sweep_file, "--out", out, "--runs", 40, "--chunk-size", 4, "--no-figures")
    res = _run(*args)
    assert res.exit_code == 130, (res.output, res.exception)
    assert res.output.strip().splitlines()[-1] == (
        "interrupted: kept 1 of 10 chunks; rerun with --resume to finish"
    )
    assert (out / MARKER_NAME).is_file()
    monkeypatch.undo()
    res = _run(*args, "--resume")
    assert res.exit_code == 0 and "kept 1 of 10 chunks" in res.output, res.output


def test_a_signal_dropped_in_the_last_step_still_ends_the_command(short, tmp_path, monkeypatch):
    """The swallowed signal without an error after it (seen once in 12 Ctrl-Cs of a cold
    `simulate paper`: the compile went on and the command wrote everything, exit status 0): the
    folder is not marked complete and the command ends as interrupted."""
    from smctrack.studies import reproduce

    real = reproduce.run_scenario

    def dropped(*a, **k):
        results = real(*a, **k)
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            pass
        return results

    monkeypatch.setattr(reproduce, "run_scenario", dropped)
    out = tmp_path / "o"
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert res.exit_code == 130, (res.output, res.exception)
    assert res.output.strip().splitlines()[-1] == (
        "interrupted: the output folder is marked INCOMPLETE; rerun the command to complete it"
    )
    assert (out / MARKER_NAME).is_file() and not _manifest(out)["complete"]
    monkeypatch.undo()
    assert _run("simulate", short, "--out", out, "--no-figures").exit_code == 0
    assert not (out / MARKER_NAME).exists() and _manifest(out)["complete"]


def test_the_interrupt_line_of_a_sweep_or_tune_folder_says_resume():
    """As the INCOMPLETE file says: a sweep or tune interrupted outside its chunks or trials
    (e.g. while its kernels compile) completes with --resume."""
    from smctrack.cli import _interrupt_note

    left = KeyboardInterrupt()
    left.left_incomplete = True  # (outdir.output_folder)
    for command, how in (("sweep", " with --resume"), ("tune", " with --resume"), ("simulate", "")):
        assert _interrupt_note([left], command) == (
            f"the output folder is marked INCOMPLETE; rerun the command{how} to complete it"
        )


def test_an_interrupt_before_the_folder_is_opened_leaves_it_as_it_was(
    sweep_file, tmp_path, monkeypatch
):
    """A Ctrl-C while the scenario loads: the line must not say that the folder (here a complete
    sweep of the same job) is marked INCOMPLETE and tell to resume it."""
    from smctrack.studies import reproduce

    out = tmp_path / "s"
    assert _run("sweep", sweep_file, "--runs", "8", "--out", out, "--no-figures").exit_code == 0
    before = _manifest(out)

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(reproduce, "resolve_scenario", boom)
    res = _run("sweep", sweep_file, "--runs", "8", "--out", out, "--no-figures", "--overwrite")
    assert res.exit_code == 130
    assert res.output.strip().splitlines()[-1] == (
        "interrupted: nothing was written to the output folder; rerun the command"
    )
    assert _manifest(out) == before and before["complete"] and not (out / MARKER_NAME).exists()


def test_an_interrupt_after_the_job_finished_says_the_folder_is_complete(
    short, tmp_path, monkeypatch
):
    from smctrack.output import report

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "metrics_table_markdown", boom)
    out = tmp_path / "o"
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert res.exit_code == 130
    assert res.output.strip().splitlines()[-1] == (
        f"interrupted: after the job had finished: {out} is complete"
    )
    assert _manifest(out)["complete"] and not (out / MARKER_NAME).exists()


def test_a_failure_without_a_signal_is_not_taken_for_one(short, tmp_path, monkeypatch):
    from smctrack.studies import reproduce

    def boom(*a, **k):
        raise RuntimeError("a real bug")

    monkeypatch.setattr(reproduce, "run_scenario", boom)
    res = _run("simulate", short, "--out", tmp_path / "o", "--no-figures")
    assert res.exit_code == 1 and isinstance(res.exception, RuntimeError)


@pytest.mark.recompiles
def test_a_signal_lost_in_a_numba_compile_leaves_a_working_cache(short, tmp_path):
    """The real compile path on a cold kernel cache: numba's cache save fails after the swallowed
    signal; the command ends with the one line and 130, and the next run uses the same cache."""
    env = {**_env(), "SMCTRACK_CACHE_DIR": str(tmp_path / "cache")}
    code = textwrap.dedent(f"""
        import signal, sys
        from numba.core import codegen
        from smctrack.cli import main

        def serialize(self):
            try:
                signal.raise_signal(signal.SIGINT)
            except KeyboardInterrupt:
                pass
            raise RuntimeError(f"no compiled object yet for {{self}}")

        codegen.CPUCodeLibrary.serialize_using_object_code = serialize
        sys.argv = ["smctrack", "simulate", {str(short)!r}, "--out", {str(tmp_path / "o")!r},
                    "--no-figures"]
        main()
        """)
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    assert proc.returncode == 130, proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.strip().splitlines()[-1] == (
        "interrupted: nothing was written to the output folder; rerun the command"
    )
    args = ["simulate", str(short), "--out", str(tmp_path / "o"), "--no-figures"]
    proc = subprocess.run(
        [sys.executable, "-m", "smctrack.cli", *args], env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr


def test_rerun_of_the_same_job_replaces_its_files_and_drops_the_stale_ones(tmp_path):
    out = tmp_path / "o"
    with output_folder(out, "simulate", "J"):
        atomic_write_text(out / "a.txt", "old a")
        atomic_write_text(out / "b.txt", "old b")
    with output_folder(out, "simulate", "J") as o:
        assert (out / "a.txt").read_text() == "old a"  # still whole while the rerun goes on
        assert o.kept == ["a.txt", "b.txt"]
        atomic_write_text(out / "a.txt", "new a")
    assert (out / "a.txt").read_text() == "new a" and not (out / "b.txt").exists()
    assert _manifest(out)["files"] == ["a.txt"]
    # with --resume (the sweep) the earlier files are results and stay
    with output_folder(out, "simulate", "J", resume=True) as o:
        atomic_write_text(out / "c.txt", "c")
    assert _manifest(out)["files"] == ["a.txt", "c.txt"]


def test_the_lock_file_is_never_followed_through_a_link(short, tmp_path):
    out, precious = tmp_path / "o", tmp_path / "precious"
    out.mkdir()
    precious.write_text("keep me")
    (out / ".smctrack.lock").symlink_to(precious)
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert res.exit_code == 2 and "is a symbolic link" in _errors(res)[0]
    assert precious.read_text() == "keep me"


def test_a_forked_child_does_not_keep_the_folder_locked(tmp_path):
    """Forked workers (the figures of reproduce) inherit the lock's descriptor; they drop it, so
    a parent killed with SIGKILL leaves the folder free even while such a child lives on."""
    out = tmp_path / "o"
    code = textwrap.dedent(f"""
        import os, sys, time
        from smctrack.output.outdir import output_folder
        with output_folder({str(out)!r}, "reproduce", "J"):
            r, w = os.pipe()
            child = os.fork()
            if child == 0:              # a child that outlives its parent
                os.write(w, b"x")       # running: its at-fork hook has dropped the lock
                time.sleep(20)
                os._exit(0)
            os.read(r, 1)  # (without this wait a loaded host may kill the parent first)
            print(child, flush=True)
            os.kill(os.getpid(), 9)
        """)
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=_env()
    )
    child = int(proc.stdout.readline())
    proc.wait()
    try:
        os.kill(child, 0)  # still alive
        with output_folder(out, "reproduce", "J", resume=True):
            pass  # not OutputBusy, although the child still runs
    finally:
        os.kill(child, signal.SIGKILL)


def test_files_accepted_with_overwrite_stay_accepted_for_reruns_and_resume(sweep_file, tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    args = ("sweep", sweep_file, "--out", out, "--no-figures")
    assert _run(*args).exit_code == 2
    assert _run(*args, "--overwrite").exit_code == 0
    res = _run(*args, "--resume")
    assert res.exit_code == 0 and "kept 1 of 1 chunks" in res.output, res.output
    assert _run(*args).exit_code == 0
    assert (out / "notes.txt").read_text() == "mine"
    assert "notes.txt" not in _manifest(out)["files"]


def test_animate_never_replaces_a_file_unless_asked(short, tmp_path):
    out = tmp_path / "frame.png"
    out.write_bytes(b"a user's picture")
    res = _run("animate", short, "--out", out, "--still", "0.1")
    assert res.exit_code == 2
    assert _errors(res) == [f"error: {out}: exists already; use --overwrite to replace it"]
    assert out.read_bytes() == b"a user's picture"
    res = _run("animate", short, "--out", out, "--still", "0.1", "--overwrite")
    assert res.exit_code == 0 and out.read_bytes().startswith(b"\x89PNG")


def test_short_runs_draw_no_pulse_after_their_end(paper, tmp_path):
    """The paper's pulses start at 9 s: a 0.3 s run's figures end at 0.3 s, without a pulse."""
    from smctrack import run_scenario
    from smctrack.output.plots import _fig_errors, _plt

    sc = paper.with_changes(final_time=0.3)
    fig = _fig_errors(_plt(), list(run_scenario(sc).values()), sc.disturbance.pulses)
    ax = fig.axes[0]
    assert ax.get_xlim()[1] < 0.5 and not ax.patches


def test_a_command_started_with_ctrl_c_ignored_keeps_it_ignored(short, tmp_path, monkeypatch):
    """A job started with SIGINT ignored (``cmd &`` in a non-interactive shell) stays
    uninterruptible by Ctrl-C, as its parent asked; SIGTERM still ends it with one line."""
    from smctrack.studies import reproduce

    seen = {}
    real = reproduce.run_scenario

    def spy(*a, **k):
        seen["int"], seen["term"] = (
            signal.getsignal(signal.SIGINT),
            signal.getsignal(signal.SIGTERM),
        )
        return real(*a, **k)

    monkeypatch.setattr(reproduce, "run_scenario", spy)
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        res = _run("simulate", short, "--out", tmp_path / "o", "--no-figures")
        after = signal.getsignal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, before)
    assert res.exit_code == 0, res.output
    assert seen["int"] is signal.SIG_IGN and after is signal.SIG_IGN
    assert callable(seen["term"]) and seen["term"] is not signal.SIG_DFL
