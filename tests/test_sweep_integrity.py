"""Sweeps never mix, trust or lose results: data-file fingerprints, chunk manifests, the
exactly-once check, streamed aggregation equal to the row-by-row one, interrupts, Dask errors."""

import csv
import io
import json
import shutil
import socket
import time

import numpy as np
import pytest

import smctrack.studies.sweep as sw
from smctrack import METRIC_KEYS, dump_scenario
from smctrack.studies.sweep import (
    SchedulerError,
    SweepIntegrityError,
    SweepInterrupted,
    SweepPlan,
    read_columns,
    run_sweep,
)

VARY = """
[sweep]
[sweep.vary."uncertainty.m_c"]
dist = "uniform"
low = 0.8
high = 1.4

[sweep.vary."controllers.ntsm.eta"]
dist = "choice"
values = [12.0, 4000.0]
"""


@pytest.fixture(scope="module")
def toml(paper):
    """0.2 s of the paper's task; ntsm diverges in the runs that draw eta = 4000."""
    return dump_scenario(paper.with_changes(final_time=0.2)) + VARY


@pytest.fixture(scope="module")
def done(toml, tmp_path_factory):
    """A finished sweep of 6 runs in chunks of 2 (copy it before changing it)."""
    out = tmp_path_factory.mktemp("done") / "s"
    summary = run_sweep(SweepPlan(toml, 6, 5, chunk_size=2), out)
    return out, summary


def _copy(done, tmp_path):
    dst = tmp_path / "s"
    shutil.copytree(done[0], dst)
    return dst


# --------------------------------------------------------------------------------------------
# 1. data files


def _csv_toml(paper, path, extra=None):
    t = np.linspace(0.0, 2.0, 41)
    np.savetxt(
        path,
        np.c_[t, 0.3 + 0.2 * t, 0.5 + 0.05 * t**2],
        delimiter=",",
        fmt="%.6g",
        header="t,x,y",
        comments="",
    )
    sc = paper.with_changes(
        final_time=0.2, reference={"kind": "csv", "file": str(path), **(extra or {})}
    )
    return dump_scenario(sc) + (
        '\n[sweep]\n[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 0.9\nhigh = 1.1\n'
    )


def test_fingerprint_covers_the_contents_of_csv_files(paper, tmp_path):
    f = tmp_path / "path.csv"
    toml = _csv_toml(paper, f)
    plan = SweepPlan(toml, 2, 0, 1)
    run_sweep(plan, tmp_path / "s")
    assert json.loads((tmp_path / "s" / "sweep.json").read_text())["data_files"] == {
        str(f.resolve()): plan.data_files[0][1]
    }
    rows = f.read_text().splitlines()
    rows[2] = "0.05,0.3105,0.5"  # move one point of the path: the same TOML, another path
    f.write_text("\n".join(rows) + "\n")
    again = SweepPlan(toml, 2, 0, 1)
    assert again.scenario_toml == plan.scenario_toml
    assert again.fingerprint != plan.fingerprint
    with pytest.raises(ValueError) as err:
        run_sweep(again, tmp_path / "s", resume=True)
    assert str(err.value).startswith(
        f"{tmp_path / 's'}: --resume: the folder holds another sweep: {f.resolve()}: the "
        "file's contents changed (sha256 "
    )


def test_csv_file_is_read_once_per_sweep(paper, tmp_path, monkeypatch):
    import smctrack.model.reference as ref

    plan = SweepPlan(_csv_toml(paper, tmp_path / "path.csv"), 4, 0, 4)
    assert plan.spec  # parses the scenario: the one read
    reads = []
    real = ref.read_path_csv
    monkeypatch.setattr(ref, "read_path_csv", lambda p: reads.append(p) or real(p))
    rows = sw.compute_chunk(plan, range(4))
    assert len(rows) == 4 * 3 and reads == []
    sc, _ = plan.run_scenario(3)
    assert sc.reference is plan.scenario.reference


def test_a_varied_csv_path_must_keep_its_rows(paper, tmp_path):
    f = tmp_path / "path.csv"
    toml = _csv_toml(paper, f, {"heading": 0.1}).replace(
        "[sweep.vary.",
        '[sweep.vary."reference.heading"]\ndist = "uniform"\nlow = 0.0\nhigh = 0.2\n\n[sweep.vary.',
        1,
    )
    plan = SweepPlan(toml, 2, 0, 1)
    sc, values = plan.run_scenario(0)
    assert sc.reference.heading == values["reference.heading"]
    f.write_text(f.read_text().replace("\n0.05,", "\n0.051,", 1))
    with pytest.raises(ValueError, match="changed during the sweep"):
        plan.run_scenario(1)


# --------------------------------------------------------------------------------------------
# 2. chunks: manifests, verification, exactly once


def test_fresh_sweep_counts_its_chunks_and_writes_manifests(done):
    out, summary = done
    assert (
        summary["chunks"],
        summary["kept_chunks"],
        summary["computed_chunks"],
        summary["recomputed_chunks"],
    ) == (3, 0, 3, 0)
    rec = json.loads((out / "chunks" / "chunk_000001.json").read_text())
    assert rec["runs"] == [2, 4] and rec["rows"] == 6
    assert rec["controllers"] == ["ntsm", "nftsm", "tntsm"]
    assert rec["fingerprint"] == json.loads((out / "sweep.json").read_text())["fingerprint"]


def _cut_at_line(path):
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:-2]))


def _cut_mid_line(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 40])


def _copied(path):
    shutil.copy(path.with_name("chunk_000000.csv"), path)
    shutil.copy(path.with_name("chunk_000000.json"), path.with_suffix(".json"))


def _no_manifest(path):
    path.with_suffix(".json").unlink()


@pytest.mark.parametrize("damage", [_cut_at_line, _cut_mid_line, _copied, _no_manifest])
def test_resume_recomputes_a_bad_chunk(done, toml, tmp_path, monkeypatch, damage):
    out = _copy(done, tmp_path)
    damage(out / "chunks" / "chunk_000002.csv")
    calls = []
    real = sw.compute_chunk
    monkeypatch.setattr(sw, "compute_chunk", lambda p, idx: calls.append(list(idx)) or real(p, idx))
    summary = run_sweep(SweepPlan(toml, 6, 5, chunk_size=2), out, resume=True)
    assert calls == [[4, 5]]
    assert (summary["kept_chunks"], summary["recomputed_chunks"], summary["computed_chunks"]) == (
        2,
        1,
        1,
    )
    assert (out / "runs.csv").read_bytes() == (done[0] / "runs.csv").read_bytes()
    assert summary["controllers"] == done[1]["controllers"]


def test_aggregation_fails_in_one_line_unless_every_run_appears_once(
    done, toml, tmp_path, monkeypatch
):
    out = _copy(done, tmp_path)
    shutil.copy(out / "chunks" / "chunk_000000.csv", out / "chunks" / "chunk_000001.csv")
    monkeypatch.setattr(sw, "_chunk_problem", lambda *a: None)  # trust every chunk on disk
    before = (out / "runs.csv").read_bytes()
    with pytest.raises(SweepIntegrityError, match="exactly once") as err:
        run_sweep(SweepPlan(toml, 6, 5, chunk_size=2), out, resume=True)
    assert "\n" not in str(err.value) and "chunk_000001.csv" in str(err.value)
    assert (out / "runs.csv").read_bytes() == before  # runs.csv untouched
    assert not list(out.rglob("*.tmp"))


def test_interrupt_raises_sweep_interrupted_with_the_chunks_on_disk(toml, tmp_path):
    plan = SweepPlan(toml, 6, 5, chunk_size=2)

    def stop_after_two(done_runs, total):
        if done_runs >= 4:
            raise KeyboardInterrupt

    with pytest.raises(SweepInterrupted) as err:
        run_sweep(plan, tmp_path / "s", progress=stop_after_two)
    assert isinstance(err.value, KeyboardInterrupt)
    assert (err.value.done_chunks, err.value.total_chunks) == (2, 3)
    assert sorted(p.name for p in (tmp_path / "s" / "chunks").iterdir()) == [
        "chunk_000000.csv",
        "chunk_000000.json",
        "chunk_000001.csv",
        "chunk_000001.json",
    ]
    assert not list((tmp_path / "s").rglob("*.tmp"))
    summary = run_sweep(plan, tmp_path / "s", resume=True)
    assert (summary["kept_chunks"], summary["computed_chunks"]) == (2, 1)


def test_resume_removes_temporary_files_of_a_killed_sweep(done, toml, tmp_path):
    out = _copy(done, tmp_path)
    for f in (out / "chunks" / ".chunk_000001.csv.abc12345.tmp", out / ".runs.csv.xyz_9876.tmp"):
        f.write_text("half")
    run_sweep(SweepPlan(toml, 6, 5, chunk_size=2), out, resume=True)
    assert not list(out.rglob("*.tmp"))


# --------------------------------------------------------------------------------------------
# 3. streamed aggregation equals the row-by-row one it replaced


def _old_rows_to_csv(rows, cols):
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(
            {
                k: ("" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k]))
                for k in cols
            }
        )
    return buf.getvalue()


def _old_read_rows(text):
    rows = list(csv.DictReader(io.StringIO(text)))
    for r in rows:
        for k, v in r.items():
            if k in ("controller", "status"):
                continue
            r[k] = None if v == "" else (int(v) if k == "run" else float(v))
    return rows


def _old_summarize(rows):
    out = {"controllers": {}}
    for label in dict.fromkeys(r["controller"] for r in rows):
        rs = [r for r in rows if r["controller"] == label]
        entry = {
            "status": {
                s: sum(r["status"] == s for r in rs) for s in ("ok", "saturated", "diverged")
            }
        }
        for k in METRIC_KEYS:
            vals = np.array([r[k] for r in rs if r[k] is not None], dtype=float)
            if vals.size == 0:
                entry[k] = None
                continue
            p5, p50, p95 = np.percentile(vals, [5, 50, 95])
            entry[k] = {
                "mean": float(vals.mean()),
                "p5": float(p5),
                "p50": float(p50),
                "p95": float(p95),
            }
        out["controllers"][label] = entry
    return out


def _old_worst(rows, key="rms_position_error"):
    worst = {}
    for label in dict.fromkeys(r["controller"] for r in rows):
        rs = [r for r in rows if r["controller"] == label]
        div = [r for r in rs if r["status"] == "diverged"]
        worst[label] = div[0]["run"] if div else max(rs, key=lambda r: r[key])["run"]
    return worst


def test_streamed_results_equal_the_old_row_by_row_ones(done, toml):
    out, summary = done
    plan = SweepPlan(toml, 6, 5, chunk_size=2)
    cols = sw._columns(plan.spec)
    rows = []
    for c in plan.chunks():  # the old pipeline: chunk text, read back, sorted, written
        rows += _old_read_rows(_old_rows_to_csv(sw.compute_chunk(plan, c), cols))
    order = {label: i for i, label in enumerate(plan.scenario.controllers)}
    rows.sort(key=lambda r: (r["run"], order[r["controller"]]))
    assert (out / "runs.csv").read_text() == _old_rows_to_csv(rows, cols)
    assert summary["controllers"] == _old_summarize(rows)["controllers"]
    assert summary["worst"] == _old_worst(rows)
    assert summary["controllers"]["ntsm"]["status"]["diverged"] > 0  # None values are covered
    stored = json.loads((out / "summary.json").read_text())
    assert stored["controllers"] == json.loads(json.dumps(summary["controllers"]))
    # the columns read back from runs.csv (what the figures use) hold the same numbers
    columns = read_columns(out / "runs.csv", block_runs=4)
    assert columns.labels == ("ntsm", "nftsm", "tntsm") and columns.runs == 6
    for k in METRIC_KEYS:
        for lab in columns.labels:
            want = [r[k] for r in rows if r["controller"] == lab and r[k] is not None]
            assert columns.metric(k, lab).tolist() == want


def test_read_columns_rejects_a_runs_file_with_a_missing_row(done, tmp_path):
    f = tmp_path / "runs.csv"
    lines = (done[0] / "runs.csv").read_text().splitlines(keepends=True)
    f.write_text("".join(lines[:5] + lines[6:]))
    with pytest.raises(SweepIntegrityError):
        read_columns(f)


# --------------------------------------------------------------------------------------------
# 4. Dask: a scheduler that does not answer, a scheduler without workers


def _unused_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_is_a_connection_error(toml, tmp_path):
    pytest.importorskip("distributed")
    addr = f"tcp://127.0.0.1:{_unused_port()}"
    t0 = time.perf_counter()
    with pytest.raises(SchedulerError) as err:
        run_sweep(SweepPlan(toml, 2, 0, 2), tmp_path / "s", scheduler=addr, scheduler_timeout=1)
    assert str(err.value) == f"cannot connect to the Dask scheduler {addr} within 1 s"
    assert isinstance(err.value, ConnectionError) and isinstance(err.value, ValueError)
    assert time.perf_counter() - t0 < 15


def test_scheduler_without_workers_says_so(toml, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=0, processes=False, host="127.0.0.1", protocol="tcp", dashboard_address=None
    ) as cluster:
        with pytest.raises(SchedulerError, match="has no workers"):
            run_sweep(
                SweepPlan(toml, 2, 0, 2),
                tmp_path / "s",
                scheduler=cluster.scheduler_address,
                scheduler_timeout=1,
            )
    with pytest.raises(ValueError, match="scheduler_timeout"):
        run_sweep(SweepPlan(toml, 2, 0, 2), tmp_path / "t", scheduler_timeout=0)


def _server(behaviour: str):
    """A local TCP server that is not Dask: ``silent`` accepts and never answers, ``junk``
    answers with bytes that are no Dask message (the handshake once read them as a 3 EiB frame
    length)."""
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    conns = []

    def serve():
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            conns.append(c)
            if behaviour == "junk":
                c.sendall(b"\xff" * 64)

    threading.Thread(target=serve, daemon=True).start()
    return srv, conns, f"tcp://127.0.0.1:{srv.getsockname()[1]}"


@pytest.mark.parametrize("behaviour", ["silent", "junk"])
def test_a_server_that_is_not_dask_is_reported_within_the_timeout(behaviour):
    pytest.importorskip("distributed")
    from smctrack.studies.sweep import connect_scheduler

    srv, conns, addr = _server(behaviour)
    t0 = time.perf_counter()
    try:
        with pytest.raises(SchedulerError) as err:
            connect_scheduler(addr, timeout=1)
    finally:
        srv.close()
        for c in conns:
            c.close()
    assert str(err.value) in (
        f"cannot connect to the Dask scheduler {addr} within 1 s",
        *(
            f"{addr} does not answer as a Dask scheduler ({n})"
            for n in ("MemoryError", "ValueError", "TypeError", "CommClosedError", "RuntimeError")
        ),
    )
    assert time.perf_counter() - t0 < 10


def test_cli_connects_before_touching_the_output_folder(toml, tmp_path):
    from click.testing import CliRunner

    from smctrack.cli import main

    f = tmp_path / "s.toml"
    f.write_text(toml)
    addr = f"tcp://127.0.0.1:{_unused_port()}"
    res = CliRunner().invoke(
        main,
        [
            "sweep",
            str(f),
            "--runs",
            "2",
            "--out",
            str(tmp_path / "o"),
            "--scheduler",
            addr,
            "--scheduler-timeout",
            "1",
        ],
    )
    assert res.exit_code == 2
    assert res.output.strip().splitlines()[-1] == (
        f"error: cannot connect to the Dask scheduler {addr} within 1 s"
    )
    assert not (tmp_path / "o").exists()


def _dask_process(*args: str):
    """``dask scheduler`` / ``dask worker`` (their modules), in its own session, quiet."""
    import subprocess
    import sys

    return subprocess.Popen(
        [sys.executable, "-m", *args, "--no-dashboard"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


@pytest.mark.parametrize("victim", ["worker", "scheduler"])
def test_a_cluster_killed_mid_sweep_ends_with_one_line_and_resumes(victim, done, toml, tmp_path):
    """SIGKILL of the last worker (Dask waited for another forever) or of the scheduler (a
    FutureCancelledError traceback) mid-sweep: one line within a bounded time, exit 1, the
    folder INCOMPLETE, and --resume (here without a cluster) keeps the finished chunks."""
    pytest.importorskip("distributed")
    import subprocess
    import sys

    f = tmp_path / "s.toml"
    f.write_text(toml)  # (the kernels are cached: `done` ran this sweep)
    out = tmp_path / "o"
    port = _unused_port()
    addr = f"tcp://127.0.0.1:{port}"
    timeout = 3
    procs = {}
    try:
        procs["scheduler"] = _dask_process(
            "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port)
        )
        procs["worker"] = _dask_process(
            "distributed.cli.dask_worker", addr, "--nthreads", "1", "--no-nanny"
        )
        args = ["sweep", str(f), "--runs", "300", "--seed", "5", "--chunk-size", "1"]
        args += ["--out", str(out), "--no-figures", "--scheduler", addr]
        sweep = subprocess.Popen(
            [sys.executable, "-m", "smctrack.cli", *args, "--scheduler-timeout", str(timeout)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        procs["sweep"] = sweep
        deadline = time.monotonic() + 40
        while len(list(out.glob("chunks/chunk_*.csv"))) < 2 and sweep.poll() is None:
            assert time.monotonic() < deadline, "no chunk was written within 40 s"
            time.sleep(0.05)
        procs[victim].kill()
        t0 = time.monotonic()
        _, err = sweep.communicate(timeout=4 * timeout + 20)
        took = time.monotonic() - t0
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert sweep.returncode == 1, err
    assert "Traceback" not in err and "Task exception" not in err, err
    why = (
        f"the Dask scheduler {addr} has had no worker for {timeout} s (--scheduler-timeout)"
        if victim == "worker"
        else f"lost the connection to the Dask scheduler {addr} mid-sweep"
    )
    assert lines[-1].startswith(f"error: {why}; kept "), err
    assert lines[-1].endswith(
        " of 300 chunks; rerun with --resume to finish (on another cluster, or without --scheduler)"
    )
    kept = int(lines[-1].split("; kept ")[1].split()[0])
    assert 2 <= kept < 300 and took < 3 * timeout + 10, (kept, took)
    assert (out / "INCOMPLETE").exists() and not (out / "runs.csv").exists()
    summary = run_sweep(SweepPlan(toml, 300, 5, chunk_size=1), out, resume=True)
    assert summary["kept_chunks"] == kept and summary["computed_chunks"] == 300 - kept
    assert not (out / "INCOMPLETE").exists()
    rows = read_columns(out / "runs.csv")
    assert rows.status.shape == (3, 300)


def test_resume_never_mixes_chunks_of_another_version_of_the_code(
    done, toml, tmp_path, monkeypatch
):
    import smctrack.kernel.jitcache as jc

    out = _copy(done, tmp_path)
    monkeypatch.setattr(jc, "code_hash", lambda *a: "an edited law")
    with pytest.raises(ValueError, match="another sweep: the smctrack code: the sweep there ran"):
        run_sweep(SweepPlan(toml, 6, 5, chunk_size=2), out, resume=True)


def test_deeply_nested_chunk_manifest_is_recomputed(done, toml, tmp_path):
    out = _copy(done, tmp_path)
    (out / "chunks" / "chunk_000000.json").write_text("[" * 100_000 + "]" * 100_000)
    summary = run_sweep(SweepPlan(toml, 6, 5, chunk_size=2), out, resume=True)
    assert summary["recomputed_chunks"] == 1 and summary["kept_chunks"] == 2
