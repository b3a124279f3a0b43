"""Bad input never escapes as a traceback and names are safe (issue 9): file-safe names, deeply
nested TOML, CSV path files, the reference robot's cost bound, sweep paths checked at load, and
the checks of saved results (.npz) before their data is read."""

from __future__ import annotations

import io
import json
import math
import os
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from pydantic import ValidationError

import smctrack
from smctrack import ScenarioError, load_scenario, loads_scenario
from smctrack.cli import main
from smctrack.control.smc import NTSMParams
from smctrack.engine.result import MAX_RESULT_SAMPLES, SIGNAL_COLUMNS, Result, ResultFileError
from smctrack.model.reference import read_path_csv
from smctrack.studies.compare import slug
from smctrack.studies.scenario import (
    MAX_NAME_LENGTH,
    MAX_PATH_CYCLES,
    MAX_SAMPLES,
    NAME_FORM,
    Scenario,
    check_name,
    validation_error_lines,
)
from smctrack.studies.sweep import SweepPlan, run_scenario_of

H = 'name = "x"\n'
C = "[controllers.ntsm]\n"
BAD_NAME = f"not a valid name: use {NAME_FORM}"


def _lines(text: str, source: str = "s.toml") -> list[str]:
    with pytest.raises(ScenarioError) as exc:
        loads_scenario(text, source)
    lines = exc.value.lines
    assert lines and all(ln.startswith(f"{source}: ") and ln.isprintable() for ln in lines)
    return lines


def _files_under(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*")}


# --------------------------------------------------------------------------------------------
# names that become file names


def test_name_form_is_stated():
    assert NAME_FORM == (
        "letters, digits, '.', '_' and '-', starting with a letter or digit, "
        "without '..', at most 64 characters"
    )


@pytest.mark.parametrize(
    "label",
    [
        "../../../../victim",
        "a/b",
        "/abs/path",
        "a\\b",
        "a b",
        "a\x00b",
        ".hidden",
        "a..b",
        "..",
        "-x",
        "_x",
        "",
        "\u00e9",
        "a\nb",
        "x" * (MAX_NAME_LENGTH + 1),
        "C:x",
        "a*",
        "nul\u202e",
    ],
)
def test_unsafe_controller_label_is_one_line(label):
    toml_key = json.dumps(label)  # a TOML basic string is a JSON string for these
    lines = _lines(H + f'[controllers.{toml_key}]\nkind = "ntsm"\n')
    assert len(lines) == 1 and lines[0].endswith(f": {BAD_NAME}"), lines
    assert lines[0].startswith("s.toml: controllers."), lines


@pytest.mark.parametrize(
    "text,line",
    [
        (
            H + '[controllers."../../v"]\nkind = "ntsm"\n',
            f's.toml: controllers."../../v": {BAD_NAME}',
        ),
        (
            H + C + '[trajectories."a/b"]\nkind = "line"\n',
            f's.toml: trajectories."a/b": {BAD_NAME}',
        ),
        ('name = "../x"\n' + C, f"s.toml: name: {BAD_NAME}"),
        (
            H + '[controllers.A]\nkind = "ntsm"\n[controllers.a]\nkind = "ntsm"\n',
            "s.toml: controllers.a: differs from 'A' only in case (the two would name the same "
            "file on "
            "a case-insensitive file system); rename one",
        ),
        (
            H + C + '[trajectories.Line]\nkind = "line"\n[trajectories.line]\n',
            "s.toml: trajectories.line: differs from 'Line' only in case (the two would name the "
            "same "
            "file on a case-insensitive file system); rename one",
        ),
        (
            H + C + '[trajectories.Reference]\nkind = "line"\n',
            "s.toml: trajectories.Reference: differs from 'reference' only in case (the two "
            "would name "
            "the same file on a case-insensitive file system); rename one",
        ),
        (
            H + C + '[compare]\ntrajectories = ["../x"]\n',
            "s.toml: compare.trajectories: unknown trajectory '../x' (known: reference)",
        ),
    ],
)
def test_names_exact_lines(text, line):
    assert line in _lines(text), _lines(text)


@pytest.mark.parametrize(
    "name", ["ntsm", "ntsm.v2", "a-b_c", "A1", "x" * MAX_NAME_LENGTH, "0", "a.b.c"]
)
def test_safe_names_are_valid_and_file_names_as_they_are(name):
    sc = loads_scenario(
        f'name = "{name}"\n[controllers."{name}"]\nkind = "ntsm"\n'
        f'[trajectories."{name}"]\nkind = "line"\n'
    )
    assert list(sc.controllers) == [name] and check_name(name) == name == slug(name)


def test_slug_refuses_an_unsafe_name():
    with pytest.raises(ValueError, match="not a valid name"):
        slug("a/b")


def test_python_api_validates_names_too():
    with pytest.raises(ValidationError, match="not a valid name"):
        Scenario(name="x", controllers={"../v": NTSMParams()})
    with pytest.raises(ValidationError, match="not a valid name"):
        Scenario.model_validate({"name": "a/b", "controllers": {"ntsm": {}}})
    with pytest.raises(ValidationError, match="only in case"):
        Scenario.model_validate(
            {"name": "x", "controllers": {"N": {"kind": "ntsm"}, "n": {"kind": "ntsm"}}}
        )


def test_builtin_scenarios_keep_valid_names():
    folder = Path(smctrack.__file__).parent / "scenarios"
    for f in folder.glob("*.toml"):
        sc = load_scenario(f)
        for n in [sc.name, *sc.controllers, *sc.trajectories]:
            assert check_name(n) == n


@pytest.mark.parametrize("label", ["../../../../victim", "sub/dir", "/tmp/abs", "nul\\u0000"])
def test_cli_simulate_signals_never_writes_outside_the_output_folder(tmp_path, label):
    case = tmp_path / "case"
    case.mkdir()
    f = case / "s.toml"
    f.write_text(f'name = "x"\nfinal_time = 0.01\n[controllers."{label}"]\nkind = "ntsm"\n')
    before = _files_under(tmp_path)
    res = CliRunner().invoke(
        main, ["simulate", str(f), "--out", str(case / "o"), "--signals", "--no-figures"]
    )
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit), res.output
    lines = res.output.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {f}: controllers."), lines
    assert _files_under(tmp_path) == before  # nothing written, not even metrics.json


# --------------------------------------------------------------------------------------------
# TOML that would crash the parser


@pytest.mark.parametrize(
    "text,line",
    [
        (
            "a = " + "[" * 600 + "]" * 600 + "\n",
            "s.toml: not valid TOML: tables and arrays nested more than 32 levels deep "
            "(at most 32 allowed)",
        ),
        (
            "a = " + "{b = " * 600 + "1" + "}" * 600 + "\n",
            "s.toml: not valid TOML: tables and arrays nested more than 32 levels deep "
            "(at most 32 allowed)",
        ),
        (
            "[" + ".".join(["a"] * 50_000) + "]\n",
            "s.toml: a: tables and arrays nested more than 32 levels deep (at most 32 allowed)",
        ),
        (
            "a = " + "[" * 40 + "]" * 40 + "\n",
            "s.toml: a: tables and arrays nested more than 32 levels deep (at most 32 allowed)",
        ),
    ],
)
def test_deep_nesting_is_one_line(text, line):
    assert _lines(text) == [line]


# --------------------------------------------------------------------------------------------
# CSV path files

CSV_CASES = {
    "field over the csv limit": (
        b"t,x,y\n0,0," + b"1" * 140_000 + b"\n1,1,1\n",
        "line 2: not valid CSV: field larger than field limit (131072)",
    ),
    "not UTF-8": (
        b"t,x,y\n0,0,0\n1,\xff,1\n",
        "cannot read: not UTF-8 text: invalid start byte at byte 14",
    ),
    "empty": (b"", "empty file: expected rows t, x, y"),
    "blank lines only": (b"\n \n", "empty file: expected rows t, x, y"),
    "header only": (b"t,x,y\n", "expected at least 2 rows (t, x, y), got 0"),
    "one row": (b"t,x,y\n0,0,0\n", "expected at least 2 rows (t, x, y), got 1"),
    "NaN": (b"t,x,y\n0,nan,0\n1,1,1\n", "line 2: non-finite value in column x (2): 'nan'"),
    "infinity": (b"t,x,y\n0,0,0\n1,1,-inf\n", "line 3: non-finite value in column y (3): '-inf'"),
    "overflowing number": (
        b"0,0,0\n1e999,1,1\n",
        "line 2: non-finite value in column t (1): '1e999'",
    ),
    "not a number": (b"t,x,y\n0,0,0\n1,abc,1\n", "line 3: not a number in column x (2): 'abc'"),
    "repeated t": (
        b"t,x,y\n0,0,0\n0,1,1\n",
        "times must increase strictly: line 3 has t = 0 after t = 0",
    ),
    "decreasing t": (
        b"t,x,y\n0,0,0\n2,1,1\n1,2,2\n",
        "times must increase strictly: line 4 has t = 1 after t = 2",
    ),
    "short row": (b"t,x,y\n0,0,0\n1,1\n", "line 3: expected 3 columns (as line 1), got 2"),
    "long row": (b"t,x,y\n0,0,0\n1,1,1,1\n", "line 3: expected 3 columns (as line 1), got 4"),
    "ragged without header": (b"0,0,0,5\n1,1,1\n", "line 2: expected 4 columns (as line 1), got 3"),
    "two columns without header": (
        b"0,1\n1,2\n",
        "line 1: expected columns t, x, y (or a header naming them), got 2 columns",
    ),
    "one column without header": (
        b"0\n1\n",
        "line 1: expected columns t, x, y (or a header naming them), got 1 column",
    ),
    "header missing y": (
        b"t,x\n0,1\n1,2\n",
        "line 1: the header needs columns t, x, y (missing y)",
    ),
    "header naming t twice": (
        b"t,x,y,t\n0,0,0,0\n1,1,1,1\n",
        "line 1: the header names column t more than once",
    ),
    "NUL byte": (b"t,x,y\n0,0\x00,0\n1,1,1\n", "line 2: not a number in column x (2): '0\\x00'"),
    "a row of commas only": (
        b"t,x,y\n0,0,0\n,,\n1,1,1\n",
        "line 3: not a number in column t (1): ''",
    ),
    "long garbage cell": (
        b"t,x,y\n0," + b"z" * 500 + b",0\n",
        "line 2: not a number in column x (2): '" + "z" * 37 + "...'",
    ),
}


@pytest.mark.parametrize("case", list(CSV_CASES), ids=list(CSV_CASES))
def test_bad_csv_is_one_line_naming_file_line_and_column(tmp_path, case):
    raw, message = CSV_CASES[case]
    f = tmp_path / "p.csv"
    f.write_bytes(raw)
    with pytest.raises(ValueError) as exc:
        read_path_csv(f)
    assert str(exc.value) == f"{f}: {message}"
    # and through a scenario: one line, the scenario file first
    s = tmp_path / "s.toml"
    s.write_text(H + C + '[trajectories.logged]\nkind = "csv"\nfile = "p.csv"\n')
    with pytest.raises(ScenarioError) as exc:
        load_scenario(s)
    line = f"{s}: trajectories.logged.file: {f}: {message}"
    assert exc.value.lines == [
        line.encode("ascii", "backslashreplace").decode() if "\x00" in line else line
    ]


def test_csv_with_a_byte_order_mark_is_read(tmp_path):
    f = tmp_path / "p.csv"
    f.write_bytes(b"\xef\xbb\xbft,x,y\r\n0,0.3,0.5\r\n1,0.5,0.6\r\n")
    np.testing.assert_array_equal(read_path_csv(f), [[0, 0.3, 0.5], [1, 0.5, 0.6]])


def test_csv_that_is_a_folder_or_a_device_is_never_read(tmp_path):
    with pytest.raises(ValueError, match="cannot read: not a regular file"):
        read_path_csv(tmp_path)
    if os.path.exists("/dev/zero"):
        with pytest.raises(ValueError, match="cannot read: not a regular file"):
            read_path_csv("/dev/zero")


def test_scenario_that_is_a_device_or_a_pipe_is_never_read(tmp_path):
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)  # reading it would block for ever
    for target in (fifo, tmp_path, *([Path("/dev/zero")] if os.path.exists("/dev/zero") else [])):
        with pytest.raises(ScenarioError) as exc:
            load_scenario(target)
        assert exc.value.lines == [f"{target}: cannot read: not a regular file"]


# --------------------------------------------------------------------------------------------
# cross-field problems found at load, with the file name: [sweep.vary] paths


def test_unknown_sweep_path_is_an_error_at_load(tmp_path):
    text = (
        H + "final_time = 1.0\n" + C + '[sweep]\nruns = 2\n[sweep.vary."robot.nope"]\n'
        'dist = "uniform"\nlow = 1.0\nhigh = 2.0\n[sweep.vary."controllers.*.eta"]\n'
        'dist = "uniform"\nlow = 1.0\nhigh = 2.0\n'
    )
    assert _lines(text) == ['s.toml: sweep.vary."robot.nope": no such field in the scenario']
    f = tmp_path / "s.toml"
    f.write_text(text)
    out = tmp_path / "o"
    res = CliRunner().invoke(main, ["sweep", str(f), "--out", str(out), "--no-figures"])
    assert res.exit_code == 2 and res.output.splitlines() == [
        f'error: {f}: sweep.vary."robot.nope": no such field in the scenario'
    ], res.output
    assert not out.exists()


def test_validation_error_lines_formats_like_the_loader():
    with pytest.raises(ValidationError) as exc:
        Scenario.model_validate(
            {"name": "x", "robot": {"d": -1.0, "m_c": True}, "controllers": {"ntsm": {}}},
            strict=True,
        )
    assert validation_error_lines(exc.value, "f.toml") == [
        "f.toml: robot.d: must be a finite number >= 0, got -1.0",
        "f.toml: robot.m_c: must be a finite number > 0, got true (boolean)",
    ]
    assert validation_error_lines(exc.value)[0] == "robot.d: must be a finite number >= 0, got -1.0"


def test_invalid_sweep_draw_names_the_field_and_reason():
    sc = loads_scenario(
        H + "final_time = 1.0\n" + C + "[sweep]\nruns = 2\n"
        '[sweep.vary."robot.d"]\ndist = "uniform"\nlow = -1.0\nhigh = -0.5\n'
    )
    from smctrack import dump_scenario

    plan = SweepPlan(dump_scenario(sc), 2, 0, 2)
    with pytest.raises(ValueError) as exc:
        run_scenario_of(plan.base_data, plan.spec, plan.seed, 0)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("sweep.vary: run 0: drawn values {'robot.d': -")
    assert "give an invalid scenario: robot.d: must be a finite number >= 0, got -" in msg


def test_invalid_sweep_draw_from_the_cli_names_the_file(tmp_path):
    f = tmp_path / "bad_draw.toml"
    f.write_text(
        H + "final_time = 0.2\n" + C + "[sweep]\nruns = 2\n"
        '[sweep.vary."robot.d"]\ndist = "uniform"\nlow = -1.0\nhigh = -0.5\n'
    )
    res = CliRunner().invoke(main, ["sweep", str(f), "--out", str(tmp_path / "o"), "--no-figures"])
    assert res.exit_code == 2
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and errors[0].startswith(f"error: {f}: sweep.vary: run 0: ")


# --------------------------------------------------------------------------------------------
# the reference robot's cost, bounded at validation


def test_fast_sinusoid_is_rejected_at_load_naming_the_field():
    assert _lines(H + C + "[reference]\nomega = 1e6\namplitude = 1e-9\n") == [
        "s.toml: reference.omega: omega x final_time / 2 pi = 4.77e+06 cycles of the path in "
        "the run, at most 1e+04 allowed (the reference robot's heading solver needs 5-12 steps "
        "per cycle); need omega <= 2.09e+03",
        "s.toml: reference.omega: omega = 1e+06 rad/s leaves 0.00628 control samples per cycle "
        "(control.period = 0.001 s), at least 10 needed; need omega <= 628",
    ]


@pytest.mark.parametrize(
    "text,line",
    [
        (
            '[trajectories.e8]\nkind = "figure_eight"\nomega = 1000.0\na = 0.001\nb = 0.0005\n',
            "s.toml: trajectories.e8.omega: 2 omega (the y motion) = 2e+03 rad/s leaves 3.14 "
            "control "
            "samples per cycle (control.period = 0.001 s), at least 10 needed; need omega <= 314",
        ),
        (
            'final_time = 1000.0\n[trajectories.c]\nkind = "circle"\nradius = 0.5\nspeed = 40.0\n',
            "s.toml: trajectories.c.speed: speed / radius x final_time / 2 pi = 1.27e+04 cycles "
            "of the "
            "path in the run, at most 1e+04 allowed (the reference robot's heading solver needs "
            "5-12 "
            "steps per cycle); need speed <= 31.4",
        ),
    ],
)
def test_other_periodic_paths_are_bounded(text, line):
    assert line in _lines(H + text + C), _lines(H + text + C)


def test_circle_tighter_than_d_is_rejected_at_load(tmp_path):
    """R > d is exactly the condition: the heading error a = phi_r - tangent angle obeys
    a' = -(v/d) sin a - v/R, which settles at sin a = -d/R (u_r > 0) iff R > d."""
    assert _lines(H + C + '[trajectories.c]\nkind = "circle"\nradius = 0.29\n') == [
        "s.toml: trajectories.c.radius: must be > robot.d = 0.3 (a tighter circle makes the "
        "reference robot reverse), got 0.29"
    ]
    sc = loads_scenario(
        H + "final_time = 5.0\n" + C + '[reference]\nkind = "circle"\nradius = 0.31\n'
    )
    sc.setups()[0].reference_samples()  # just above d: builds, never reverses


def test_spline_with_too_many_pieces_is_rejected(tmp_path):
    n = int(MAX_PATH_CYCLES) + 2
    f = tmp_path / "p.csv"
    t = np.linspace(0.0, 30.0, n)
    np.savetxt(f, np.column_stack([t, 0.2 * t, 0.01 * np.sin(t)]), delimiter=",")
    s = tmp_path / "s.toml"
    s.write_text(H + C + f'[trajectories.logged]\nkind = "csv"\nfile = "{f.name}"\n')
    with pytest.raises(ScenarioError) as exc:
        load_scenario(s)
    assert exc.value.lines == [
        f"{s}: trajectories.logged.file: the spline has {n - 1} pieces within the run "
        "(0 <= t <= final_time), at most 1e+04 allowed (the reference robot's heading solver "
        "needs several steps per piece); use fewer rows"
    ]


def test_paths_within_the_bounds_are_valid():
    # 628 rad/s = 10 samples per cycle at h = 1 ms (exactly at the bound), 100 cycles in 1 s
    loads_scenario(
        H
        + "final_time = 1.0\n"
        + C
        + f"[reference]\nomega = {2 * math.pi / 10 / 1e-3!r}\namplitude = 1e-6\n"
    )
    # the paper's sinusoid at the longest control period: 10 samples per cycle
    loads_scenario(H + "final_time = 10.0\n[control]\nperiod = 1.0\n" + C)


def test_sinusoid_at_the_cost_bound_builds_quickly():
    """A path at the cycle bound per second of run: the reference robot costs what the bound
    says (1-2.3 ms per cycle on the development machine; generous margin here)."""
    sc = loads_scenario(
        H + "final_time = 1.0\n" + C + "[reference]\nomega = 600.0\namplitude = 1e-5\n"
    )
    t0 = time.perf_counter()
    sc.setups()[0].reference_samples()
    assert time.perf_counter() - t0 < 10.0  # 95 cycles


# --------------------------------------------------------------------------------------------
# saved results (.npz): checked before their data is read


def _result(n: int = 5) -> Result:
    return Result(
        t=np.linspace(0.0, 1.0, n),
        data=np.zeros((n, len(SIGNAL_COLUMNS))),
        ref=np.zeros((n, 9)),
        controller="ntsm",
        label="ntsm",
    )


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _header(**extra) -> np.ndarray:
    return np.array(json.dumps({"controller": "ntsm", "label": "ntsm", **extra}))


def _crafted(shapes: dict, header=None) -> bytes:
    """A zip whose .npy headers announce ``shapes`` (float64) and whose data is 1 MiB at most."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for key, shape in shapes.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array_header_1_0(
                    fh, {"descr": "<f8", "fortran_order": False, "shape": shape}
                )
                fh.write(bytes(min(8 * math.prod(shape), 1 << 20)))
        b = io.BytesIO()
        np.save(b, _header() if header is None else header)
        zf.writestr("header.npy", b.getvalue())
    return buf.getvalue()


T5, D5, R5 = np.linspace(0, 1, 5), np.zeros((5, len(SIGNAL_COLUMNS))), np.zeros((5, 9))
GOOD = dict(t=T5, data=D5, ref=R5, header=_header())
NPZ_CASES = {
    "empty file": (lambda g: b"", "empty file"),
    "truncated": (lambda g: g[: len(g) // 2], "not an .npz archive (no zip directory)"),
    "renamed .npy": (
        lambda g: (lambda b: (np.save(b, T5), b.getvalue())[1])(io.BytesIO()),
        "not an .npz archive (no zip directory)",
    ),
    "text": (lambda g: b"not a zip", "not an .npz archive (no zip directory)"),
    "unknown header key": (
        lambda g: _npz(**{**GOOD, "header": _header(foo=1)}),
        "header: unknown key 'foo' (known: controller, label, status, t_stop, meta)",
    ),
    "header not JSON": (
        lambda g: _npz(**{**GOOD, "header": np.array("{")}),
        "header: not valid JSON: Expecting property name enclosed in double "
        "quotes: line 1 column 2 (char 1)",
    ),
    "header too deep": (
        lambda g: _npz(**{**GOOD, "header": np.array("[" * 10**5 + "]" * 10**5)}),
        "header: not valid JSON: maximum recursion depth exceeded while decoding "
        "a JSON array from a unicode string",
    ),
    "header of numbers": (
        lambda g: _npz(**{**GOOD, "header": np.arange(3.0)}),
        "header: expected one string of at most 1000000 characters, got shape (3,) dtype '<f8'",
    ),
    "label not a string": (
        lambda g: _npz(**{**GOOD, "header": np.array(json.dumps({"controller": "a", "label": 3}))}),
        "header: label: expected a string, got int",
    ),
    "unknown status": (
        lambda g: _npz(**{**GOOD, "header": _header(status="weird")}),
        "header: status: expected one of ok, saturated, diverged, got 'weird'",
    ),
    "bad robot geometry": (
        lambda g: _npz(**{**GOOD, "header": _header(meta={"robot": {"d": "x"}})}),
        "header: meta.robot.d: Input should be a valid number, unable to parse string as a number",
    ),
    "bad true_d": (
        lambda g: _npz(**{**GOOD, "header": _header(meta={"true_d": {}})}),
        "header: meta.true_d: expected a finite number > 0",
    ),
    "1-D data": (
        lambda g: _npz(**{**GOOD, "data": np.zeros(5)}),
        "data: expected shape (n, 34) (or (n, 29): saved before the estimate columns, "
        "(n, 27): before the slip columns), got (5,)",
    ),
    "other length": (
        lambda g: _npz(**{**GOOD, "ref": np.zeros((4, 9))}),
        "ref: expected 5 rows (as t), got 4",
    ),
    "integer times": (
        lambda g: _npz(**{**GOOD, "t": np.arange(5)}),
        "t: expected float64 values, got dtype '<i8'",
    ),
    "object array": (
        lambda g: _npz(**{**GOOD, "data": np.array([None] * 5, dtype=object)}),
        "data: expected float64 values, got dtype '|O'",
    ),
    "missing member": (
        lambda g: _npz(t=T5, data=D5, header=_header()),
        "expected the arrays data.npy, header.npy, ref.npy, t.npy; missing ref.npy",
    ),
    "extra member": (
        lambda g: _npz(**GOOD, more=T5),
        "expected the arrays data.npy, header.npy, ref.npy, t.npy; unexpected 'more.npy'",
    ),
    "times decreasing": (
        lambda g: _npz(**{**GOOD, "t": T5[::-1].copy()}),
        "t: the times are not finite and strictly increasing",
    ),
    "4e7 x 27 zeros": (
        lambda g: _crafted({"t": (4 * 10**7,), "data": (4 * 10**7, 27), "ref": (4 * 10**7, 9)}),
        "t: expected 1 to 10000001 samples, got 40000000",
    ),
    "header announces more than the member holds": (
        lambda g: _crafted({"t": (10**6,), "data": (10**6, 27), "ref": (10**6, 9)}),
        "t: the member holds 1048704 bytes, its header announces 8000128",
    ),
}


@pytest.mark.parametrize("case", list(NPZ_CASES), ids=list(NPZ_CASES))
def test_bad_npz_is_one_line(tmp_path, case):
    make, reason = NPZ_CASES[case]
    good = _result().save(tmp_path / "good.npz").read_bytes()
    f = tmp_path / "bad.npz"
    f.write_bytes(make(good))
    t0 = time.perf_counter()
    with pytest.raises(ResultFileError) as exc:
        Result.load(f)
    assert time.perf_counter() - t0 < 2.0  # nothing large is read
    assert str(exc.value) == f"{f}: not a saved smctrack result: {reason}"
    res = CliRunner().invoke(main, ["animate", str(f), "--out", str(tmp_path / "a.gif")])
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit)
    assert res.output.splitlines() == [f"error: {f}: not a saved smctrack result: {reason}"]
    assert not (tmp_path / "a.gif").exists()


def test_result_round_trip_and_the_sample_cap(tmp_path):
    assert MAX_RESULT_SAMPLES == MAX_SAMPLES + 1
    r = _result()
    back = Result.load(r.save(tmp_path / "r.npz"))
    np.testing.assert_array_equal(back.t, r.t)
    np.testing.assert_array_equal(back.data, r.data)
    assert (back.controller, back.label, back.status, back.meta) == ("ntsm", "ntsm", "ok", {})
