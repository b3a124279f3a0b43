"""The documentation stays true: README snippets run, public objects have real docstrings whose
examples pass."""

import doctest
import inspect
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import click
import pytest

import smctrack

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def _public():
    for name in smctrack.__all__:
        obj = getattr(smctrack, name)
        if not (name.isupper() or name.startswith("__")):
            yield name, obj


def test_readme_python_snippets_run_in_order(tmp_path):
    blocks = _python_blocks(README.read_text(encoding="utf-8"))
    assert len(blocks) >= 4
    script = tmp_path / "readme_snippets.py"
    script.write_text("\n\n".join(blocks), encoding="utf-8")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    env.pop("PYTHONPATH", None)
    env["PYTHONPATH"] = str(Path(smctrack.__file__).parent.parent)
    out = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "<Result 'tntsm' (tntsm): 5001 samples" in out.stdout
    assert {"tntsm.png", "tntsm.csv", "tntsm.npz"} <= {p.name for p in tmp_path.iterdir()}


@pytest.mark.parametrize("name,obj", list(_public()), ids=[n for n, _ in _public()])
def test_public_objects_have_more_than_a_one_line_docstring(name, obj):
    doc = inspect.getdoc(obj) or ""
    assert len([ln for ln in doc.splitlines() if ln.strip()]) >= 2, name


@pytest.mark.parametrize("name,obj", list(_public()), ids=[n for n, _ in _public()])
def test_docstring_examples_of_public_objects_pass(name, obj, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    finder = doctest.DocTestFinder(recurse=False)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in finder.find(obj, name, globs={}):
        runner.run(test)
    assert runner.failures == 0, name


def test_readme_lists_every_extra_once():
    import tomllib

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    text = README.read_text(encoding="utf-8")
    for name in extras:
        assert text.count(f"| `{name}` |") == 1, name


def test_readme_tells_how_to_get_the_venv_into_the_shell():
    text = README.read_text(encoding="utf-8")
    quick = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    first = re.search(r"```bash\n(.*?)```", quick, flags=re.S).group(1)
    assert [ln.split()[0:2] for ln in first.splitlines()] == [
        ["make", "reproduce"],
        ["make", "test"],
    ]
    assert ". .venv/bin/activate" in quick and "pip install -e ." in text


@pytest.mark.parametrize("doc", ["docs/scenario-format.md", "docs/api/parameters.md"])
def test_docs_table_of_controllers_is_the_registry(doc):
    """The controllers table between the markers is generated from the registry: a law added,
    removed or retitled there without the docs fails here (the message holds the new table)."""
    text = (ROOT / doc).read_text(encoding="utf-8")
    block = r"<!-- controllers: generated[^\n]*-->\n\n(.*?)\n<!-- end controllers -->"
    m = re.search(block, text, re.S)
    assert m, f"{doc}: the generated controllers table is missing"
    expected = smctrack.CONTROLLERS.markdown_table()
    assert m.group(1) == expected, f"{doc}: replace the controllers table by\n{expected}"


def _section(text: str, title: str) -> str:
    return text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]


def test_readme_gym_section_runs_on_its_own(tmp_path):
    """The blocks above run in one namespace in the test above; a newcomer copies only the
    Gymnasium section, which must import what it uses (it once used ``st`` unimported)."""
    pytest.importorskip("gymnasium")
    blocks = _python_blocks(_section(README.read_text(encoding="utf-8"), "Gymnasium environment"))
    assert blocks
    script = tmp_path / "readme_gym.py"
    script.write_text("\n\n".join(blocks), encoding="utf-8")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    env["PYTHONPATH"] = str(Path(smctrack.__file__).parent.parent)
    out = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.count("rms position error") == 3


def test_the_all_extra_is_every_other_extra():
    """README: `all` is "all of the above"."""
    import tomllib

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    (spec,) = extras["all"]
    named = set(re.fullmatch(r"smctrack\[(.*)\]", spec).group(1).split(","))
    assert named == set(extras) - {"all"}


def _make_plan(target: str, tmp_path) -> list[str]:
    """The pip install lines that ``make TARGET`` would run in a checkout without a venv."""
    res = subprocess.run(
        ["make", "-n", "-C", str(ROOT), target, f"VENV={tmp_path / 'venv'}"],
        capture_output=True,
        text=True,
        check=True,
    )
    return [ln for ln in res.stdout.splitlines() if "pip install" in ln and "--upgrade" not in ln]


@pytest.mark.skipif(not shutil.which("make"), reason="needs make")
def test_make_reproduce_installs_the_package_alone_and_make_test_the_test_extras(tmp_path):
    """The paper's study needs no extra: make reproduce installs `.` only (its own stamp),
    make test adds `.[test]`."""
    reproduce = _make_plan("reproduce", tmp_path)
    assert reproduce and all(ln.endswith(" -e .") for ln in reproduce), reproduce
    test = _make_plan("test", tmp_path)
    assert test[-1].endswith("-e '.[test]'"), test


def test_readme_synopses_name_every_option_of_each_command():
    """The README's command-line block lists each command's options (--plant, --profile,
    --precision included)."""
    from smctrack.cli import main

    text = README.read_text(encoding="utf-8")
    block = re.search(r"## Command line\n+```bash\n(.*?)```", text, flags=re.S).group(1)
    synopsis: dict[str, str] = {}
    name = None
    for line in block.splitlines():
        if line.startswith("smctrack "):
            name = line.split()[1]
            synopsis[name] = synopsis.get(name, "") + " " + line
        elif line.startswith(" ") and name:
            synopsis[name] += " " + line
    for cmd_name in (
        "simulate",
        "reproduce",
        "compare",
        "animate",
        "sweep",
        "tune",
        "excite",
        "identify",
    ):
        cmd = main.commands[cmd_name]
        for p in cmd.params:
            if not isinstance(p, click.Option) or p.name == "help":
                continue
            flags = [*p.opts, *p.secondary_opts]
            assert any(re.search(rf"{re.escape(f)}(?![\w-])", synopsis[cmd_name]) for f in flags), (
                cmd_name,
                flags,
            )


@pytest.mark.parametrize(
    ("command", "files"),
    [
        ("sweep", ["runs.csv", "runs.parquet", "sweep.json", "scenario.toml", "summary.json"]),
        ("tune", ["best.toml", "trials.parquet", "tune.json", "report.html", "validation.md"]),
    ],
)
def test_readme_lists_the_outputs_of_sweep_and_tune(command, files):
    text = README.read_text(encoding="utf-8")
    bullet = re.split(rf"\n- `{command}[` ]", text, maxsplit=1)[1].split("\n- `", 1)[0]
    for f in files:
        assert f"`{f}`" in bullet, f


def test_outputs_md_says_resume_is_for_sweep_and_tune():
    text = (ROOT / "docs" / "outputs.md").read_text(encoding="utf-8")
    assert "**`--resume`** (sweep and tune" in text and "(sweep only)" not in text


def test_benchmark_history_records_and_the_files_docs_cite():
    """benchmarks/history.jsonl is one JSON record per line with the fields benchmarks/_history.py
    documents; every benchmarks/ file the docs name exists."""
    import json

    lines = (ROOT / "benchmarks" / "history.jsonl").read_text(encoding="utf-8").splitlines()
    assert lines
    for ln in lines:
        rec = json.loads(ln)
        assert {"date", "commit", "host", "benchmark", "command", "numbers"} <= set(rec), ln[:80]
        assert re.fullmatch(r"\d{4}-\d\d-\d\d(T\d\d:\d\d(:\d\d)?\+00:00)?", rec["date"]), rec
        assert isinstance(rec["numbers"], dict) and rec["numbers"], rec["benchmark"]
    docs = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").rglob("*.md"))]
    for doc in docs:
        for name in re.findall(r"benchmarks/[\w./-]+\.(?:py|jsonl|json)\b", doc.read_text("utf-8")):
            assert (ROOT / name).exists(), (doc.name, name)
