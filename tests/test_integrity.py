"""Links, races and FIFOs: no command writes through a link to a file outside its output folder.

Every file smctrack writes in an output folder (its bookkeeping: lock, journal, manifest,
INCOMPLETE; its outputs: metrics, chunks, tables, figures, npz/csv/parquet, a study's database)
is replaced by a hard link and by a symbolic link to a file outside, the command runs again, and
the outside file must be byte-identical afterwards while the command either refuses with one
line or writes safely (a rename replaces the name, never the file it named).
"""

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner

from smctrack import dump_scenario
from smctrack.cli import main
from smctrack.output.io import atomic_write_bytes, makedirs, read_regular
from smctrack.output.outdir import (
    JOURNAL_NAME,
    LOCK_NAME,
    MANIFEST_NAME,
    MARKER_NAME,
    OutputError,
    UnsafePath,
    output_folder,
)

SRC = str(Path(__file__).resolve().parents[1] / "src")
BOOKKEEPING = (LOCK_NAME, JOURNAL_NAME, MANIFEST_NAME, MARKER_NAME)


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _errors(res):
    return [ln for ln in res.output.splitlines() if ln.startswith("error: ")]


def _env():
    return {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _refused_or_safe(res) -> str:
    """'wrote' (exit 0, or 3: finished with diverged runs) or 'refused' (exit 2, one error line,
    no traceback)."""
    assert res.exception is None or isinstance(res.exception, SystemExit), res.output
    assert "Traceback" not in res.output
    if res.exit_code in (0, 3):
        return "wrote"
    assert res.exit_code == 2 and len(_errors(res)) == 1, res.output
    return "refused"


def _link(path: Path, target: Path, kind: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_symlink() or path.exists():
        path.unlink()
    if kind == "hard":
        os.link(target, path)
    else:
        path.symlink_to(target)


def _link_all(out: Path, names, outside: Path, kind: str) -> dict[Path, bytes]:
    """Each of ``names`` (below ``out``) replaced by a ``kind`` link to its own outside file;
    returns the outside files' contents."""
    outside.mkdir(exist_ok=True)
    before = {}
    for name in names:
        target = outside / name.replace("/", "__")
        target.write_bytes(f"precious, not smctrack's: {name}\n".encode())
        before[target] = target.read_bytes()
        _link(out / name, target, kind)
    return before


def _untouched(before: dict[Path, bytes]) -> None:
    for target, data in before.items():
        assert target.read_bytes() == data, target
        assert not target.is_symlink()
    outside = {t.parent for t in before}
    for d in outside:  # nothing else appeared there (no temporary file, no folder)
        assert sorted(p.name for p in d.iterdir()) == sorted(
            t.name for t in before if t.parent == d
        )


def _files(out: Path) -> list[str]:
    import json

    return json.loads((out / MANIFEST_NAME).read_text())["files"]


# -- the bookkeeping files ----------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["hard", "sym"])
@pytest.mark.parametrize("name", BOOKKEEPING)
def test_a_linked_bookkeeping_file_is_never_written_through(short, tmp_path, name, kind):
    """(A hard-linked lock file was truncated and rewritten with 'PID simulate'.)"""
    out = tmp_path / "o"
    out.mkdir()
    before = _link_all(out, [name], tmp_path / "outside", kind)
    res = _run("simulate", short, "--out", out, "--no-figures")
    how = _refused_or_safe(res)
    _untouched(before)
    if name == LOCK_NAME:  # written in place (the holder's pid): refused, naming the file
        assert how == "refused" and f"{out / LOCK_NAME}:" in _errors(res)[0]
        assert ("hard links" if kind == "hard" else "symbolic link") in _errors(res)[0]
    else:  # replaced by a rename, or created afresh: the link is gone, the folder complete
        assert how == "wrote" and not (out / MARKER_NAME).exists()
        assert not (out / name).is_symlink()
        assert not (out / name).exists() or (out / name).stat().st_nlink == 1


@pytest.mark.parametrize("name", BOOKKEEPING)
def test_a_folder_in_place_of_a_bookkeeping_file_is_one_line(short, tmp_path, name):
    """(It was `cannot write the outputs: ..smctrack.json.RANDOM.tmp: Is a directory`, exit 1.)"""
    out = tmp_path / "o"
    (out / name).mkdir(parents=True)
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert _refused_or_safe(res) == "refused"
    assert _errors(res)[0].startswith(f"error: {out / name}: ") and (out / name).is_dir()


def test_a_hard_link_made_to_the_lock_while_it_is_held_is_not_written(tmp_path):
    """The holder's pid goes only into a lock file that no other name shares: a job started
    after someone linked the lock elsewhere refuses it."""
    out, outside = tmp_path / "o", tmp_path / "outside.txt"
    with output_folder(out, "simulate", "J"):
        pass
    outside.write_text("keep me\n")
    (out / LOCK_NAME).unlink()
    os.link(outside, out / LOCK_NAME)
    with pytest.raises(OutputError, match="hard links"), output_folder(out, "simulate", "J"):
        pass
    assert outside.read_text() == "keep me\n"


# -- every output of every command ----------------------------------------------------------------


@pytest.mark.parametrize(
    "command,extra",
    [
        ("simulate", ["--signals", "--no-figures"]),  # metrics.json, signals_*.npz
        ("sweep", ["--runs", "4", "--chunk-size", "2", "--no-figures"]),  # chunks, runs.*
        ("compare", ["--no-figures"]),  # compare.json, ranking.md/.csv/.parquet, report.html
    ],
)
def test_every_output_linked_outside_stays_untouched(
    command, extra, short, sweep_file, compare_scenario_file, tmp_path
):
    """Run once; then each file the job wrote becomes a hard link (rerun: written safely, by a
    rename) and a symbolic link (rerun: refused, one line) to its own outside file."""
    src = {"simulate": short, "sweep": sweep_file, "compare": compare_scenario_file}[command]
    done = 3 if command == "compare" else 0  # (its scenario has a controller that diverges)
    out = tmp_path / "o"
    assert _run(command, src, "--out", out, *extra).exit_code == done
    files = _files(out)
    assert len(files) >= 4, files
    for kind, want in (("hard", "wrote"), ("sym", "refused")):
        before = _link_all(out, files, tmp_path / f"outside-{kind}", kind)
        res = _run(command, src, "--out", out, *extra)
        assert _refused_or_safe(res) == want, (kind, res.output)
        _untouched(before)
        if kind == "hard":
            assert all((out / f).stat().st_nlink == 1 for f in files)
        else:
            assert "outside the output folder" in _errors(res)[0]
            for f in files:  # restore the folder for the next kind
                (out / f).unlink()
            assert _run(command, src, "--out", out, *extra, "--overwrite").exit_code == done


def test_figures_linked_outside_stay_untouched(short, tmp_path):
    out = tmp_path / "o"
    assert _run("simulate", short, "--out", out).exit_code == 0
    pngs = [f for f in _files(out) if f.endswith(".png")]
    assert len(pngs) >= 6
    before = _link_all(out, pngs, tmp_path / "outside", "hard")
    assert _refused_or_safe(_run("simulate", short, "--out", out)) == "wrote"
    _untouched(before)


def test_outputs_planted_as_links_in_a_new_folder(short, tmp_path):
    """Links at output names in a folder smctrack has not written: foreign files, refused; with
    --overwrite a hard link is replaced (by a rename) and a symbolic link refused."""
    out = tmp_path / "o"
    out.mkdir()
    hard = _link_all(out, ["metrics.json"], tmp_path / "outside-hard", "hard")
    res = _run("simulate", short, "--out", out, "--no-figures")
    assert _refused_or_safe(res) == "refused" and "--overwrite" in _errors(res)[0]
    res = _run("simulate", short, "--out", out, "--no-figures", "--overwrite")
    assert _refused_or_safe(res) == "wrote"
    _untouched(hard)
    sym = _link_all(out, ["metrics.json"], tmp_path / "outside-sym", "sym")
    res = _run("simulate", short, "--out", out, "--no-figures", "--overwrite")
    assert _refused_or_safe(res) == "refused"
    _untouched(sym)


def test_animate_replaces_a_link_only_with_overwrite(short, tmp_path):
    precious = tmp_path / "outside.gif"
    precious.write_bytes(b"GIF89a precious")
    for target in (precious, tmp_path / "missing.gif"):  # a link, and a dangling one
        gif = tmp_path / "a.gif"
        _link(gif, target, "sym")
        res = _run("animate", short, "--out", gif, "--frames", "2", "--controller", "ntsm")
        assert _refused_or_safe(res) == "refused" and "--overwrite" in _errors(res)[0]
        assert gif.is_symlink() and not (tmp_path / "missing.gif").exists()
    _link(gif, precious, "hard")
    res = _run(
        "animate", short, "--out", gif, "--frames", "2", "--controller", "ntsm", "--overwrite"
    )
    assert _refused_or_safe(res) == "wrote"
    assert precious.read_bytes() == b"GIF89a precious" and gif.stat().st_nlink == 1
    _link(gif, precious, "sym")
    res = _run(
        "animate", short, "--out", gif, "--frames", "2", "--controller", "ntsm", "--overwrite"
    )
    assert _refused_or_safe(res) == "wrote"  # the link replaced, not the file it named
    assert precious.read_bytes() == b"GIF89a precious" and not gif.is_symlink()


def test_a_tune_study_linked_outside_is_refused(tmp_path):
    pytest.importorskip("optuna")
    from smctrack import builtin_scenario

    f = tmp_path / "tune.toml"
    f.write_text(dump_scenario(builtin_scenario("paper").with_changes(final_time=1.0, name="t")))
    out = tmp_path / "o"
    args = ["tune", f, "--controller", "ntsm", "--draws", "2", "--seed", "3", "--no-figures"]
    assert _run(*args, "--trials", "2", "--out", out).exit_code == 0
    outputs = [f for f in _files(out) if not f.startswith("study.db")]
    # the outputs as hard links: a resume rewrites them by renames
    before = _link_all(out, outputs, tmp_path / "outside-out", "hard")
    res = _run(*args, "--trials", "3", "--out", out, "--resume")
    assert _refused_or_safe(res) == "wrote"
    _untouched(before)
    # the database (SQLite writes into it in place) and its side files: refused when linked
    for name in ("study.db", "study.db-journal", "study.db-wal"):
        for kind in ("hard", "sym"):
            outside = tmp_path / f"outside-db-{kind}-{name}"
            outside.mkdir()
            target = outside / name
            if name == "study.db":
                shutil.copyfile(out / name, target)
            else:
                target.write_bytes(b"precious side file\n")
            data = target.read_bytes()
            saved = tmp_path / "saved.db"
            shutil.copyfile(out / "study.db", saved)
            _link(out / name, target, kind)
            res = _run(*args, "--trials", "4", "--out", out, "--resume")
            assert _refused_or_safe(res) == "refused", (name, kind, res.output)
            assert name in _errors(res)[0], res.output
            assert target.read_bytes() == data and sorted(outside.iterdir()) == [target]
            (out / name).unlink()
            if name == "study.db":
                shutil.copyfile(saved, out / name)
            saved.unlink()


# -- the output folder given as a link ----------------------------------------------------------


def test_a_symlinked_out_is_refused_and_a_symlinked_parent_is_not(short, tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    res = _run("simulate", short, "--out", tmp_path / "link", "--no-figures")
    assert _refused_or_safe(res) == "refused"
    assert "is a symbolic link" in _errors(res)[0] and str(real) in _errors(res)[0]
    assert list(real.iterdir()) == []
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    res = _run("simulate", short, "--out", tmp_path / "dangling", "--no-figures")
    assert _refused_or_safe(res) == "refused" and not (tmp_path / "nowhere").exists()
    # only the last component counts: a parent that is a link (/tmp -> /private/tmp) is fine
    res = _run("simulate", short, "--out", tmp_path / "link" / "sub", "--no-figures")
    assert _refused_or_safe(res) == "wrote" and (real / "sub" / "metrics.json").is_file()


# -- a component swapped for a symbolic link while the job writes --------------------------------


#: swaps OUT/chunks (a folder) and OUT/chunks.lnk (a link to an outside folder) atomically
#: (renameat2 RENAME_EXCHANGE) until OUT/stop appears or after ROUNDS swaps
SWAPPER = """
import ctypes, os, sys
out, outside, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3])
real, link = (os.path.join(out, n).encode() for n in ("chunks", "chunks.lnk"))
os.symlink(outside, link)
libc = ctypes.CDLL(None, use_errno=True)
def swap():
    if libc.renameat2(-100, real, -100, link, 2) != 0:  # AT_FDCWD, RENAME_EXCHANGE
        raise OSError(ctypes.get_errno(), "renameat2")
swap(); swap()
print("ready", flush=True)
done = 0
while done < rounds and not os.path.exists(os.path.join(out, "stop")):
    swap()
    done += 1
if done % 2:
    swap()
print(done, flush=True)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="renameat2 is Linux's")
def test_a_component_swapped_for_a_link_during_writes_never_redirects_them(tmp_path):
    """(A sweep's chunks/ swapped for a link to an outside folder received a chunk's temporary
    file.)  Bounded: 300 writes while another process swaps chunks/ and a link to an outside
    folder, atomically, in a loop (at most 100000 swaps); on the old code 3-12 of the writes
    landed outside."""
    out, outside = tmp_path / "o", tmp_path / "outside"
    outside.mkdir()
    refused = 0
    with output_folder(out, "sweep", "J", overwrite=True):
        makedirs(out / "chunks")
        swapper = subprocess.Popen(
            [sys.executable, "-c", SWAPPER, str(out), str(outside), "100000"],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            if swapper.stdout.readline().strip() != "ready":  # (renameat2 missing: no race)
                pytest.skip("renameat2(RENAME_EXCHANGE) is not available here")
            for i in range(300):
                try:
                    atomic_write_bytes(out / "chunks" / f"c{i}.csv", b"rows\n" * 50)
                except (UnsafePath, OSError):
                    refused += 1
        finally:
            (out / "stop").touch()
            swaps = int(swapper.communicate(timeout=60)[0].split()[-1])
    assert list(outside.iterdir()) == []
    assert swaps > 0 and refused < 300
    assert (out / "chunks").is_dir() and not (out / "chunks").is_symlink()


def test_makedirs_never_makes_a_folder_through_a_link(tmp_path):
    out, outside = tmp_path / "o", tmp_path / "outside"
    outside.mkdir()
    with output_folder(out, "tune", "J"):
        (out / "sub").symlink_to(outside)
        with pytest.raises(UnsafePath):
            makedirs(out / "sub" / "ntsm")
    assert list(outside.iterdir()) == []


# -- FIFOs ---------------------------------------------------------------------------------------


def test_a_fifo_chunk_does_not_block_sweep_resume(sweep_file, tmp_path):
    """(A FIFO at chunks/chunk_000003.csv made sweep --resume block for ever.)  It is a damaged
    chunk: recomputed, the FIFO replaced."""
    out = tmp_path / "s"
    args = ["sweep", sweep_file, "--out", out, "--runs", "6", "--chunk-size", "1", "--no-figures"]
    assert _run(*args).exit_code == 0
    chunk = out / "chunks" / "chunk_000003.csv"
    data = chunk.read_bytes()
    chunk.unlink()
    os.mkfifo(chunk)
    cmd = [sys.executable, "-m", "smctrack.cli", *map(str, args), "--resume"]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "kept 5 of 6 chunks" in proc.stdout + proc.stderr
    assert chunk.is_file() and chunk.read_bytes() == data


def test_fifo_bookkeeping_files_do_not_block(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    for name in (MANIFEST_NAME, JOURNAL_NAME, MARKER_NAME):
        os.mkfifo(out / name)
    code = textwrap.dedent(f"""
        from smctrack.output.io import atomic_write_text
        from smctrack.output.outdir import output_folder
        with output_folder({str(out)!r}, "simulate", "J"):
            atomic_write_text({str(out / "a.txt")!r}, "a")
    """)
    proc = subprocess.run(
        [sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / MANIFEST_NAME).is_file() and not (out / MARKER_NAME).exists()


def test_read_regular_refuses_what_is_not_a_regular_file(tmp_path):
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(OSError, match="not a regular file"):
        read_regular(tmp_path / "fifo")
    (tmp_path / "f").write_text("x")
    (tmp_path / "l").symlink_to(tmp_path / "f")
    with pytest.raises(OSError):
        read_regular(tmp_path / "l")
    assert read_regular(tmp_path / "l", follow=True) == b"x"
