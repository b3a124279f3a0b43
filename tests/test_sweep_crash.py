"""A sweep killed (SIGKILL) at random points and resumed each time ends with the same runs.csv,
byte for byte, as an uninterrupted sweep."""

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import smctrack
from smctrack import dump_scenario

VARY = """
[sweep]
[sweep.vary."uncertainty.m_c"]
dist = "uniform"
low = 0.8
high = 1.4

[sweep.vary."initial.phi"]
dist = "uniform"
low = 0.0
high = 1.0
"""


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
def test_sigkilled_sweep_resumes_to_identical_results(paper, tmp_path):
    f = tmp_path / "crash.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.3)) + VARY)
    src = str(Path(smctrack.__file__).resolve().parents[1])
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH")) if p),
    }

    def cmd(out):
        return [
            sys.executable,
            "-m",
            "smctrack.cli",
            "sweep",
            str(f),
            "--runs",
            "256",
            "--seed",
            "7",
            "--chunk-size",
            "4",
            "--out",
            str(out),
            "--resume",
            "--no-figures",
        ]

    def started(proc, out, since):
        """Seconds until the sweep begins its work (sweep.json written), None if it ended."""
        while proc.poll() is None:
            try:
                if (out / "sweep.json").stat().st_mtime_ns >= since:
                    return
            except FileNotFoundError:
                pass
            time.sleep(0.01)
        return

    since = time.time_ns()
    ref = subprocess.Popen(
        cmd(tmp_path / "ref"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    started(ref, tmp_path / "ref", since)
    t0 = time.perf_counter()
    _, err = ref.communicate()
    assert ref.returncode == 0, err.decode()
    work = time.perf_counter() - t0  # the chunks and the aggregation, without the start-up

    out = tmp_path / "killed"
    rng = random.Random(20261215)
    kills = 0
    for _ in range(20):
        since = time.time_ns()
        proc = subprocess.Popen(
            cmd(out), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        started(proc, out, since)
        left = 1 - len(list((out / "chunks").glob("chunk_*.json"))) / 64  # work left, roughly
        try:
            _, err = proc.communicate(timeout=rng.uniform(0.0, 1.2 * max(left, 0.3) * work))
            assert proc.returncode == 0, err.decode()  # it finished before the kill
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.communicate()
            kills += 1
            if kills == 5:
                break
    assert kills == 5
    last = subprocess.run(cmd(out), env=env, capture_output=True, text=True)
    assert last.returncode == 0, last.stderr
    assert (out / "runs.csv").read_bytes() == (tmp_path / "ref" / "runs.csv").read_bytes()
    assert not list(out.rglob("*.tmp"))
