"""Reliability: every class of bad input gives a clear one-line error (never a traceback or NaN),
guarded numerics, divergence and saturation reporting, atomic outputs."""

from __future__ import annotations

import copy
import json
import math
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from pydantic import ValidationError

import smctrack
from smctrack import (
    CONTROLLERS,
    KinematicGains,
    NFTSMParams,
    NTSMParams,
    RobotParams,
    ScenarioError,
    Setup,
    TNTSMParams,
    TrackingController,
    compute_metrics,
    dump_scenario,
    loads_scenario,
    simulate,
)
from smctrack.cli import main
from smctrack.control.smc import surface_and_term
from smctrack.output.io import atomic_write_bytes, atomic_write_json, atomic_write_text, json_safe
from smctrack.studies.scenario import Scenario, _format_errors, _validate

PAPER_TEXT = (Path(smctrack.__file__).parent / "scenarios" / "paper.toml").read_text()
PAPER = tomllib.loads(PAPER_TEXT)
H = 'name = "x"\n'
#: the registered law kinds, as the "must be one of" messages list them
KINDS = ", ".join(f"'{k}'" for k in smctrack.CONTROLLERS)
C = "[controllers.ntsm]\n"
PULSE = '[[disturbance.pulses]]\nstart = 1.0\nwidth = {w}\nchannel = "{c}"\namplitude = 1.0\n'


def _lines(text: str, source: str = "s.toml") -> list[str]:
    with pytest.raises(ScenarioError) as exc:
        loads_scenario(text, source)
    lines = exc.value.lines
    assert lines and all(ln.startswith(f"{source}: ") and ln.isprintable() for ln in lines)
    return lines


# --------------------------------------------------------------------------------------------
# every class of bad input: the exact line the user sees (docs/scenario-format.md lists them)

EXACT = {
    "boolean for a number": (
        H + C + "eta = true\n",
        "s.toml: controllers.ntsm.eta: must be a finite number > 0, got true (boolean)",
    ),
    "boolean for an integer": (
        H + C + "p = true\n",
        "s.toml: controllers.ntsm.p: must be an integer > 0, odd, with 1 < p/q < 2, "
        "got true (boolean)",
    ),
    "string for a number": (
        H + '[robot]\nm_c = "30"\n' + C,
        's.toml: robot.m_c: must be a finite number > 0, got "30" (string)',
    ),
    "float for an integer": (
        H + "[control]\nsubsteps = 2.0\n" + C,
        "s.toml: control.substeps: must be an integer in [1, 1000], got 2.0 (float)",
    ),
    "number for a string": (
        "name = 3\n" + C,
        "s.toml: name: must be a non-empty string, got 3 (integer)",
    ),
    "array for a number": (
        H + "final_time = [30.0]\n" + C,
        "s.toml: final_time: must be a finite number in (0, 100000], got an array",
    ),
    "table for a number": (
        H + "final_time = { value = 30.0 }\n" + C,
        "s.toml: final_time: must be a finite number in (0, 100000], got a table",
    ),
    "date for a number": (
        H + "final_time = 1979-05-27\n" + C,
        "s.toml: final_time: must be a finite number in (0, 100000], got 1979-05-27 (date)",
    ),
    "number for a table": (
        H + "robot = 1.0\n" + C,
        "s.toml: robot: must be a table, got 1.0 (float)",
    ),
    "NaN": (
        H + "[initial]\nphi = nan\n" + C,
        "s.toml: initial.phi: must be a finite number, got nan",
    ),
    "infinity": (
        H + '[reference]\nkind = "sinusoid"\nomega = inf\n' + C,
        "s.toml: reference.omega: must be a finite number >= 0, got inf",
    ),
    "float literal beyond double range": (
        H + "[robot]\nI_c = 1e400\n" + C,
        "s.toml: robot.I_c: must be a finite number > 0, got inf",
    ),
    "huge integer": (
        H + "[control]\nsubsteps = 100000000000000000000000000000\n" + C,
        "s.toml: control.substeps: must be an integer in [1, 1000], got 100000...(30 digits)",
    ),
    "integer beyond double range": (
        H + "final_time = 1" + "0" * 400 + "\n" + C,
        "s.toml: final_time: must be a finite number in (0, 100000], "
        "got 100000...(401 digits) (integer)",
    ),
    "negative mass": (
        H + "[robot]\nm_c = -30.0\n" + C,
        "s.toml: robot.m_c: must be a finite number > 0, got -30.0",
    ),
    "zero wheel radius": (
        H + "[robot]\nr = 0\n" + C,
        "s.toml: robot.r: must be a finite number > 0, got 0",
    ),
    "d = 0 with the reference robot": (
        H + "[robot]\nd = 0.0\n" + C,
        "s.toml: robot.d: must be > 0: the reference robot is built with the plant's "
        "tracked-point offset d, got 0.0",
    ),
    "tiny r: derived inertia overflows": (
        H + "[robot]\nr = 1e-200\n" + C,
        "s.toml: robot: the nominal plant's mbar, Ibar overflow(s): the values are too large "
        "(or r too small) to simulate",
    ),
    "huge uncertainty factor": (
        H + "[uncertainty]\nm_c = 1e308\n" + C,
        "s.toml: uncertainty: the true (nominal x uncertainty) plant's mbar, Ibar, m_c d "
        "overflow(s): the values are too large (or r too small) to simulate",
    ),
    "even p": (
        H + C + "p = 6\n",
        "s.toml: controllers.ntsm: p, q: must be positive odd integers, got p=6, q=5",
    ),
    "p/q outside (1, 2)": (
        H + C + "p = 11\nq = 5\n",
        "s.toml: controllers.ntsm: p/q: must satisfy 1 < p/q < 2, got 11/5",
    ),
    "gamma <= p/q": (
        H + "[controllers.nftsm]\ngamma = 1.2\n",
        "s.toml: controllers.nftsm.gamma: must exceed p/q = 1.4, got 1.2",
    ),
    "zero gain": (
        H + C + "eta = 0\n",
        "s.toml: controllers.ntsm.eta: must be a finite number > 0, got 0",
    ),
    "zero boundary layer": (
        H + C + "boundary_layer = 0.0\n",
        "s.toml: controllers.ntsm.boundary_layer: must be a finite number > 0, got 0.0",
    ),
    "negative pulse width": (
        H + PULSE.format(w=-1.0, c="u") + C,
        "s.toml: disturbance.pulses[0].width: must be a finite number >= 0, got -1.0",
    ),
    "pulse channel of the other frame": (
        H + PULSE.format(w=1.0, c="right") + C,
        "s.toml: disturbance.pulses[0].channel: must be one of ('u', 'w') for frame "
        "'reduced', got 'right'",
    ),
    "zero torque limit": (
        H + "[control]\ntorque_limit = 0.0\n" + C,
        "s.toml: control.torque_limit: must be a finite number > 0, got 0.0",
    ),
    "zero period": (
        H + "[control]\nperiod = 0.0\n" + C,
        "s.toml: control.period: must be a finite number in (0, 1], got 0.0",
    ),
    "period longer than the run": (
        H + "final_time = 0.0005\n" + C,
        "s.toml: control.period: must be <= final_time = 0.0005, got 0.001",
    ),
    "final time not a whole number of periods": (
        H + "final_time = 1.0\n[control]\nperiod = 0.3\n" + C,
        "s.toml: final_time: must be a whole number of control periods (0.3 s), "
        "got 1 s = 3.33333 periods",
    ),
    "denormal period (infinitely many samples)": (
        H + "final_time = 1.0\n[control]\nperiod = 5e-324\n" + C,
        "s.toml: final_time: final_time / control.period = inf samples, at most 1e+07 allowed",
    ),
    "too many RK4 steps": (
        H + "final_time = 1000.0\n[control]\nperiod = 0.0001\nsubsteps = 1000\n" + C,
        "s.toml: control.substeps: samples x substeps = 1e+10 RK4 steps, at most 1e+09 allowed",
    ),
    "initial state beyond the divergence bound": (
        H + "[initial]\nu = 1e5\n" + C,
        "s.toml: initial.u: must lie within control.state_bound = 10000, got 100000",
    ),
    "reference leaves the divergence bound": (
        H + "final_time = 100000.0\n[control]\nperiod = 0.1\n" + C,
        "s.toml: reference: the path reaches |x| = 2e+04, |y| = 0.5 before final_time, beyond "
        "control.state_bound = 10000 (the run would stop as diverged)",
    ),
    "d too small for the reference (stiff heading)": (
        H + "[robot]\nd = 1e-6\n" + C,
        "s.toml: robot.d: too small for reference: final_time x peak speed / d = 7.63e+06 "
        "exceeds 1e+05 (the reference robot's heading is too stiff to integrate); need "
        "d >= 7.63e-05",
    ),
    "reference values overflow": (
        H + '[reference]\nkind = "sinusoid"\namplitude = 1e200\nomega = 1e200\n' + C,
        "s.toml: reference: its speed or acceleration overflows; use smaller values",
    ),
    "unknown key": (
        H + "[robot]\nmass_c = 30.0\n" + C,
        "s.toml: robot.mass_c: unknown key; did you mean 'm_c'?",
    ),
    "unknown key spelt like its table's kind": (  # the key was taken for pydantic's tag
        H + '[controllers.x]\nkind = "ntsm"\nntsm = 1\n',
        "s.toml: controllers.x.ntsm: unknown key; 'ntsm' is this table's kind (kind = "
        '"ntsm"), not a key (allowed keys: eta, kappa, lam, p, q, switching, boundary_layer, '
        "kind)",
    ),
    "unknown key spelt like a trajectory's kind": (
        H + C + "[trajectories.circle]\ncircle = 1.0\n",
        "s.toml: trajectories.circle.circle: unknown key; 'circle' is this table's kind (kind = "
        '"circle"), not a key (allowed keys: kind, cx, cy, radius, speed, phase, direction)',
    ),
    "unknown key spelt like the reference's kind": (
        H + '[reference]\nkind = "sinusoid"\nsinusoid = 1.0\n' + C,
        "s.toml: reference.sinusoid: unknown key; 'sinusoid' is this table's kind (kind = "
        '"sinusoid"), not a key (allowed keys: kind, a, x0, y0, amplitude, omega)',
    ),
    "unknown table": (
        H + "[robt]\nm_c = 30.0\n" + C,
        "s.toml: robt: unknown key; did you mean 'robot'?",
    ),
    "gain of another controller kind": (
        H + C + "theta = 5.0\n",
        "s.toml: controllers.ntsm.theta: unknown key for kind 'ntsm'; 'theta' is a parameter "
        "of tntsm",
    ),
    "unknown controller kind": (
        H + '[controllers.fast]\nkind = "tnstm"\n',
        f's.toml: controllers.fast.kind: must be one of {KINDS}, got "tnstm"; '
        "did you mean 'tntsm'?",
    ),
    "controller without kind": (
        H + "[controllers.fast]\neta = 5.0\n",
        f"s.toml: controllers.fast.kind: missing; must be one of {KINDS} "
        "(or name the table after one)",
    ),
    "unknown switching": (
        H + C + 'switching = "sgn"\n',
        "s.toml: controllers.ntsm.switching: must be one of 'sign', 'sat', 'tanh', got \"sgn\"; "
        "did you mean 'sign'?",
    ),
    "reference of unknown kind": (
        H + '[reference]\nkind = "spiral"\n' + C,
        "s.toml: reference.kind: must be one of 'sinusoid', 'line', 'circle', 'figure_eight', "
        "'waypoints', 'csv', got \"spiral\"",
    ),
    "missing name": (C, "s.toml: name: missing; must be a non-empty string"),
    "empty name": ('name = ""\n' + C, "s.toml: name: must be a non-empty string"),
    "no controllers": (
        H,
        "s.toml: controllers: missing; must be a table of at least one controller table "
        "([controllers.NAME])",
    ),
    "empty controllers": (
        H + "[controllers]\n",
        "s.toml: controllers: must be a table of at least one controller table "
        "([controllers.NAME])",
    ),
    "missing pulse field": (
        H + '[[disturbance.pulses]]\nstart = 1.0\nwidth = 1.0\nchannel = "u"\n' + C,
        "s.toml: disturbance.pulses[0].amplitude: missing; must be a finite number",
    ),
    "d-hat outside its projection interval": (
        H + "[kinematic]\ndhat_min = 0.5\ndhat_max = 1.0\n" + C,
        "s.toml: kinematic.dhat0: must lie in [dhat_min, dhat_max] = [0.5, 1.0], got 0.0",
    ),
    "assumption that is not text": (
        H + "[assumptions]\nx = 1\n" + C,
        "s.toml: assumptions.x: must be a string, got 1 (integer)",
    ),
    "newline in a key (escaped, still one line)": (
        H + '[controllers."a\\nb"]\nkind = "ntsm"\nfoo = 1\n',
        's.toml: controllers."a\\nb".foo: unknown key '
        "(allowed keys: eta, kappa, lam, p, q, switching, boundary_layer, kind)",
    ),
    "unicode key": (
        H + '[robot]\n"m_c\u00e9" = 1.0\n' + C,
        "s.toml: robot.\"m_c\u00e9\": unknown key; did you mean 'm_c'?",
    ),
    "invalid TOML": ("name = \n", "s.toml: not valid TOML: Invalid value (at line 1, column 8)"),
    "duplicated key": (
        H + H + C,
        "s.toml: not valid TOML: Cannot overwrite a value (at line 2, column 11)",
    ),
    "truncated file": (
        H + "[controllers.nt",
        "s.toml: not valid TOML: Expected ']' at the end of a table declaration "
        "(at end of document)",
    ),
    "control character": (
        H + "\x00" + C,
        "s.toml: not valid TOML: Invalid statement (at line 2, column 1)",
    ),
}


@pytest.mark.parametrize("case", list(EXACT), ids=list(EXACT))
def test_bad_input_gives_this_exact_line(case):
    text, line = EXACT[case]
    assert line in _lines(text), _lines(text)


@pytest.mark.parametrize(
    "table,lines",
    [
        (  # pydantic's own text: "Tuple should have at least 1 item after validation, not 0"
            "[compare.conditions.wet]\ntrajectories = []\n",
            [
                "s.toml: compare.conditions.wet.trajectories: must be an array of at least one "
                "string"
            ],
        ),
        (  # a table: "at least one entry", not "at least 1 entry"
            "[sweep]\nvary = {}\n",
            ["s.toml: sweep.vary: must be a table of at least one entry"],
        ),
        (  # and a second line saying the array is too short
            "[compare]\ntrajectories = [1]\n",
            ["s.toml: compare.trajectories[0]: must be a string, got 1 (integer)"],
        ),
        (
            "[compare.conditions.wet]\ntrajectories = [1]\n",
            ["s.toml: compare.conditions.wet.trajectories[0]: must be a string, got 1 (integer)"],
        ),
        (  # one "missing" line per missing cell, without the allowed values
            '[reference]\nkind = "waypoints"\npoints = [[0.0, 0.0, 0.0], []]\n',
            ["s.toml: reference.points[1]: must be an array of 3 numbers, got 0"],
        ),
        (
            '[reference]\nkind = "waypoints"\npoints = [[0.0, 0.0, 0.0], [1.0, 2.0]]\n',
            ["s.toml: reference.points[1]: must be an array of 3 numbers, got 2"],
        ),
        (
            '[reference]\nkind = "waypoints"\npoints = 3\n',
            ["s.toml: reference.points: must be an array of arrays, got 3 (integer)"],
        ),
        (  # "got ()"
            '[compare.conditions.wet]\n"robot.m_c" = []\n',
            [
                's.toml: compare.conditions.wet."robot.m_c": must be a finite number (the '
                "field's new value), got an array"
            ],
        ),
    ],
)
def test_empty_and_short_arrays_give_one_house_style_line(table, lines):
    assert _lines(H + C + table) == lines


def test_several_problems_give_one_line_each():
    text = (
        H + "[robot]\nm_c = -1.0\nb = true\nmass = 2\n[control]\nperiod = nan\n" + C + "p = 7.0\n"
    )
    lines = _lines(text)
    assert len(lines) == 5, lines
    for path in ("robot.m_c", "robot.b", "robot.mass", "control.period", "controllers.ntsm.p"):
        assert sum(f"s.toml: {path}:" in ln for ln in lines) == 1, (path, lines)


def _numeric_leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numeric_leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _numeric_leaves(v, (*path, i))
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        yield path, obj


def _shown(path) -> str:
    return "".join(
        f"[{p}]"
        if isinstance(p, int)
        else ("." if i else "") + (f'"{p}"' if "." in p else p)  # dotted keys: [sweep.vary."a.b"]
        for i, p in enumerate(path)
    )


def _set(data, path, value):
    data = copy.deepcopy(data)
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return data


NUMERIC = list(_numeric_leaves(PAPER))


@pytest.mark.parametrize(
    "bad,kind",
    [
        (True, "(boolean)"),
        (False, "(boolean)"),
        ("1", "(string)"),
        ([1.0], "an array"),
        ({"v": 1.0}, "a table"),
    ],
)
def test_every_numeric_field_rejects_other_types(bad, kind):
    """Booleans are never numbers (pydantic's lax mode would take true as 1)."""
    assert len(NUMERIC) > 40
    for path, _ in NUMERIC:
        with pytest.raises(ValidationError) as exc:
            _validate(_set(PAPER, path, bad))
        lines = _format_errors(exc.value, "s.toml")
        assert lines == [ln for ln in lines if ln.startswith("s.toml: ")]
        mine = [ln for ln in lines if ln.startswith(f"s.toml: {_shown(path)}: ")]
        assert len(mine) == 1 and kind in mine[0], (path, lines)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_every_float_field_rejects_non_finite(bad):
    floats = [(p, v) for p, v in NUMERIC if isinstance(v, float)]
    assert len(floats) > 30
    for path, _ in floats:
        with pytest.raises(ValidationError) as exc:
            _validate(_set(PAPER, path, bad))
        lines = _format_errors(exc.value, "s.toml")
        assert any(
            ln.startswith(f"s.toml: {_shown(path)}: must be a finite number")
            and ln.endswith(f"got {bad!r}")
            for ln in lines
        ), (path, lines)


# ranges of the issue: (table, key, first bad value, allowed text, a value at the edge that loads)
RANGES = [
    ("robot", "m_c", 0.0, "> 0", 1e-3),
    ("robot", "I_c", 0.0, "> 0", 1e-3),
    ("robot", "m_w", -1e-9, ">= 0", 0.0),
    ("robot", "I_w", -1e-9, ">= 0", 0.0),
    ("robot", "I_m", -1e-9, ">= 0", 0.0),
    ("robot", "r", 0.0, "> 0", 1e-3),
    ("robot", "b", 0.0, "> 0", 1e-3),
    ("robot", "d", -1e-9, ">= 0", 0.05),
    ("uncertainty", "m_c", 0.0, "> 0", 1e-3),
    ("kinematic", "k1", 0.0, "> 0", 1e-6),
    ("kinematic", "k2", 0.0, "> 0", 1e-6),
    ("kinematic", "adaptation_gain", -1e-9, ">= 0", 0.0),
    ("reference", "a", 0.0, "> 0", 1e-3),
    ("reference", "amplitude", -1e-9, ">= 0", 0.0),
    ("reference", "omega", -1e-9, ">= 0", 0.0),
    ("control", "period", 0.0, "in (0, 1]", 1e-4),
    ("control", "period", 1.5, "in (0, 1]", 1.0),
    ("control", "substeps", 0, "in [1, 1000]", 1000),
    ("control", "torque_limit", 0.0, "> 0", 1e-3),
    ("control", "state_bound", 0.0, "> 0", 1e3),
    ("controllers.ntsm", "eta", 0.0, "> 0", 1e-6),
    ("controllers.ntsm", "lam", 0.0, "> 0", 1e-6),
    ("controllers.ntsm", "kappa", -1e-9, ">= 0", 0.0),
    ("controllers.ntsm", "boundary_layer", 0.0, "> 0", 1e-6),
    ("controllers.nftsm", "mu", -1e-9, ">= 0", 0.0),
    ("controllers.tntsm", "theta", 0.0, "> 0", 1e-6),
    ("controllers.tntsm", "singular_floor", 0.0, "> 0", 1e-12),
    ("controllers.ntsm", "q", 0, "> 0", 5),
]


@pytest.mark.parametrize(
    "table,key,bad,allowed,edge", RANGES, ids=[f"{t}.{k}={b}" for t, k, b, _, _ in RANGES]
)
def test_ranges_of_the_issue(table, key, bad, allowed, edge):
    path = (*table.split("."), key)
    with pytest.raises(ValidationError) as exc:
        _validate(_set(PAPER, path, bad))
    lines = _format_errors(exc.value, "s.toml")
    assert any(ln.startswith(f"s.toml: {'.'.join(path)}: ") and allowed in ln for ln in lines), (
        lines
    )
    assert _validate(_set(PAPER, path, edge))  # the edge of the range is accepted


def test_pulse_width_zero_and_kappa_zero_are_valid():
    sc = loads_scenario(H + PULSE.format(w=0.0, c="u") + C + "kappa = 0.0\n")
    assert sc.disturbance.pulses[0].width == 0.0 and sc.controllers["ntsm"].kappa == 0.0


def test_with_changes_is_validated_the_same_way(paper):
    with pytest.raises(ScenarioError) as exc:
        paper.with_changes(robot={"d": 0.0})
    assert exc.value.lines == [
        "paper (changed): robot.d: must be > 0: the reference robot is built with the plant's "
        "tracked-point offset d, got 0.0"
    ]
    with pytest.raises(ScenarioError, match="boolean"):
        paper.with_changes(final_time=True)


def test_huge_odd_integers_are_an_error_not_an_overflow():
    """p/q with 400-digit integers would overflow float division; the check is exact."""
    big = 10**400 + 1
    lines = _lines(H + C + f"p = {big}\nq = 3\n")
    assert len(lines) == 1 and "p/q: must satisfy 1 < p/q < 2" in lines[0]
    assert len(lines[0]) <= 400
    with pytest.raises(ValueError, match="1 < p/q < 2"):
        NTSMParams(p=big, q=3)


# --------------------------------------------------------------------------------------------
# the CLI: status 2, one line per problem, nothing written


@pytest.fixture
def runner():
    return CliRunner()


def _bad_file(tmp_path, text, name="bad.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


@pytest.mark.parametrize("command", ["simulate", "reproduce"])
def test_cli_invalid_scenario_status_2_and_nothing_written(runner, tmp_path, command):
    f = _bad_file(tmp_path, H + "[robot]\nm_c = true\nd = 0\n[control]\nperiod = inf\n" + C)
    out = tmp_path / "out" / "nested"
    args = (
        ["simulate", str(f), "--out", str(out)]
        if command == "simulate"
        else ["reproduce", "--scenario", str(f), "--out", str(out)]
    )
    res = runner.invoke(main, args)
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit)
    lines = res.output.splitlines()
    assert lines == [
        f"error: {f}: robot.m_c: must be a finite number > 0, got true (boolean)",
        f"error: {f}: control.period: must be a finite number in (0, 1], got inf",
    ]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "make,expect,code",
    [
        (lambda d: d / "missing.toml", "no such file", 2),
        (lambda d: d, "cannot read", 2),
        (
            lambda d: (d / "latin1.toml").write_bytes(b'name = "\xe9"\n') and d / "latin1.toml",
            "not UTF-8 text: invalid continuation byte at byte 8",
            2,
        ),
        (lambda d: "nosuchbuiltin", "scenario: no built-in scenario 'nosuchbuiltin'", 2),
    ],
)
def test_cli_unreadable_scenarios(runner, tmp_path, make, expect, code):
    target = make(tmp_path)
    out = tmp_path / "o"
    res = runner.invoke(main, ["simulate", str(target), "--out", str(out)])
    assert res.exit_code == code and isinstance(res.exception, SystemExit), res.output
    lines = res.output.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], lines
    assert not out.exists()


def test_cli_reproduce_checks_controllers_and_variants_before_writing(runner, tmp_path):
    f = _bad_file(tmp_path, H + C)
    out = tmp_path / "o"
    res = runner.invoke(main, ["reproduce", "--scenario", str(f), "--out", str(out)])
    assert res.exit_code == 2
    assert res.output == (
        f"error: {f}: controllers: reproduce needs tables ntsm, nftsm and "
        "tntsm; missing nftsm, tntsm\n"
    )
    # valid at 1 ms, but the 0.1 ms sensitivity run would need 2e7 samples
    f = _bad_file(
        tmp_path,
        H + "final_time = 2000.0\n" + C + "[controllers.nftsm]\n[controllers.tntsm]\n",
        "long.toml",
    )
    res = runner.invoke(main, ["reproduce", "--scenario", str(f), "--out", str(out)])
    assert res.exit_code == 2
    assert res.output == (
        f"error: {f}: final_time: final_time / control.period = 2e+07 samples, "
        "at most 1e+07 allowed (in the sensitivity run 'h = 0.1 ms, sign'; use "
        "--no-sensitivity to skip it)\n"
    )
    assert not out.exists()


def test_reproduce_checks_its_preconditions_before_writing(tmp_path):
    """study.check_reproducible is the one check (the CLI calls it too): st.reproduce refuses a
    scenario without the paper's controllers, or whose sensitivity variant is invalid, with the
    CLI's lines and before anything is written."""
    out = tmp_path / "o"
    few = loads_scenario(H + C, "few.toml")
    with pytest.raises(ScenarioError) as exc:
        smctrack.reproduce(out, few)
    assert exc.value.lines == [
        "x: controllers: reproduce needs tables ntsm, nftsm and tntsm; missing nftsm, tntsm"
    ]
    long = loads_scenario(
        H + "final_time = 2000.0\n" + C + "[controllers.nftsm]\n[controllers.tntsm]\n", "long.toml"
    )
    with pytest.raises(ScenarioError) as exc:
        smctrack.reproduce(out, long)
    assert exc.value.lines == [
        "x: final_time: final_time / control.period = 2e+07 samples, at "
        "most 1e+07 allowed (in the sensitivity run 'h = 0.1 ms, sign'; "
        "use --no-sensitivity to skip it)"
    ]
    assert not out.exists()
    smctrack.check_reproducible(long, sensitivity=False)  # the variants are not run then
    with pytest.raises(ScenarioError) as exc:
        smctrack.check_reproducible(few, source="my.toml")
    assert exc.value.lines[0].startswith("my.toml: controllers: ")
    import inspect

    from smctrack import cli

    assert "_variant" not in inspect.getsource(cli)  # the CLI only parses and calls


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_cli_unwritable_output_exits_1_without_traceback(runner, tmp_path, paper):
    f = _bad_file(tmp_path, dump_scenario(paper.with_changes(final_time=0.01)), "ok.toml")
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    res = runner.invoke(main, ["simulate", str(f), "--out", str(locked / "o"), "--no-figures"])
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit)
    assert res.output.splitlines()[-1].startswith("error: cannot write the outputs: ")


def test_cli_output_path_that_is_a_file_exits_1(runner, tmp_path, paper):
    f = _bad_file(tmp_path, dump_scenario(paper.with_changes(final_time=0.01)), "ok.toml")
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder")
    res = runner.invoke(main, ["simulate", str(f), "--out", str(blocker / "o"), "--no-figures"])
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit), res.output
    assert res.output.splitlines()[-1].startswith("error: cannot write the outputs: ")
    assert blocker.read_text() == "a file, not a folder"


# --------------------------------------------------------------------------------------------
# guarded numerics

EPS = [0.0, -0.0, 5e-324, -5e-324, 1e-300, -1e-250, 1e-200, 1e-160, 1e-17, 0.3, -2.0]


@pytest.mark.parametrize(
    "params",
    [
        NTSMParams(),
        NFTSMParams(),
        TNTSMParams(),
        NTSMParams(p=5, q=3, switching="sat"),
        NFTSMParams(p=9, q=7, gamma=1.3, mu=0.0),
        TNTSMParams(p=5, q=3, singular_floor=1e-300),
        TNTSMParams(singular_floor=5e-324, switching="tanh"),
        NFTSMParams(p=19, q=11, gamma=1.75),
    ],
)
def test_every_fractional_power_is_safe_at_and_near_zero(params):
    """eps1, eps2 = 0 exactly, signed zeros and values whose powers underflow: all finite."""
    for eps1 in EPS:
        for eps2 in EPS:
            for t in (0.0, 0.05, 50.0):
                s, acc = surface_and_term(params, t, eps1, eps2, 0.7)
                assert math.isfinite(s) and math.isfinite(acc), (params, eps1, eps2, s, acc)


def test_laws_at_exactly_zero_error_have_exact_values():
    """At eps1 = eps2 = 0 only the T-NTSM's floored singular term and the switching remain."""
    for p in (NTSMParams(), NFTSMParams()):
        assert surface_and_term(p, 0.3, 0.0, 0.0, 0.0) == (0.0, 0.0)
    p = TNTSMParams(switching="sat", boundary_layer=1.0)
    s0, t = 0.5, 0.1
    s, acc = surface_and_term(p, t, 0.0, 0.0, s0)
    decay = math.exp(-p.theta * t) * s0
    assert s == pytest.approx(-decay)
    sing = p.theta * decay * p.singular_floor ** (1 - p.alpha) / (p.lam * p.alpha)
    assert acc == pytest.approx(sing + p.eta * s + p.kappa * max(-1.0, s / 1.0))


def test_singular_term_underflow_is_continuous():
    """|eps2|^alpha underflows below ~1e-230: the term goes smoothly to its limit, no 0/0."""
    p = NTSMParams(kappa=0.0)
    a = [surface_and_term(p, 0.0, 0.0, e, 0.0)[1] for e in (1e-150, 1e-200, 1e-240, 1e-300)]
    assert all(math.isfinite(x) and 0.0 <= x < 1e-80 for x in a)


def test_tracking_controller_with_zero_velocity_error_exactly(paper):
    """V = V_d exactly (eps2 = 0 in both channels) for every law, first step and later."""
    setup = paper.setups(["tntsm"])[0]
    ref = setup.reference_samples(np.array([0.0, 1e-3]))
    for name, spec in CONTROLLERS.items():
        c = TrackingController(
            spec.params(), KinematicGains(), RobotParams(), period=1e-3, torque_limit=30.0
        )
        X = np.array([0.1, 0.4, 1.0, 0.0, 0.0])
        for first in (1.0, 0.0):
            state = c.init()
            state[-1] = first
            probe, _ = c.step(0.0, ref.data[0], X, (0.0, 0.0), state)
            X[3:5] = probe["vd"]
            out, nxt = c.step(0.0, ref.data[0], X, (0.0, 0.0), state)
            assert np.all(np.isfinite(out["tau"])) and np.all(np.abs(out["tau"]) <= 30.0), name
            assert np.all(np.isfinite(nxt))


def test_non_finite_state_is_divergence_with_time():
    """A huge initial velocity overflows the torques or the state within a sample or two:
    diverged at t = 0 or one period later, metrics None.

    (The kinematic-only baseline imposes V = V_d, so its velocity never overflows.)"""
    for name, spec in CONTROLLERS.items():
        if name == "kinematic":
            continue
        r = simulate(
            Setup(
                controller=spec.params(),
                initial=(0.0, 0.0, 1.0, 1e200, 0.0),
                final_time=0.1,
                state_bound=1e300,
            )
        )
        assert r.status == "diverged" and r.t_stop in (0.0, 1e-3), name
        m = compute_metrics(r)
        assert m["status"] == "diverged" and m["t_stop"] == r.t_stop
        assert all(m[k] is None for k in smctrack.METRIC_KEYS)
        json.dumps(m, allow_nan=False)


def test_large_initial_velocity_diverges_beyond_the_bound():
    r = simulate(
        Setup(
            controller=TNTSMParams(),
            initial=(0.0, 0.0, 1.0, 900.0, 0.0),
            final_time=1.0,
            state_bound=1e3,
        )
    )
    assert r.status == "diverged" and 0.0 <= r.t_stop < 1.0
    assert np.all(np.isfinite(r.data[:-1]))
    assert r.n == round(r.t_stop / 1e-3) + 1


def test_unstable_gain_diverges_with_status_and_time_for_every_law():
    """Every terminal law (NTSM, NFTSM, T-NTSM): eta too large at h = 10 ms diverges."""
    for name, spec in CONTROLLERS.items():
        if not {"eta", "lam"} <= set(spec.params.model_fields):
            continue
        r = simulate(
            Setup(
                controller=spec.params(eta=200.0, kappa=0.0, switching="sat"),
                period=0.01,
                final_time=10.0,
                state_bound=1e3,
            )
        )
        assert r.status == "diverged" and 0.0 < r.t_stop < 10.0, name
        assert r.t[-1] == r.t_stop and np.all(np.isfinite(r.data))
        ok = simulate(
            Setup(
                controller=spec.params(eta=5.0, kappa=0.0, switching="sat"),
                period=0.01,
                final_time=10.0,
                state_bound=1e3,
            )
        )
        assert ok.status == "ok", name


def test_saturation_is_reported_and_absent_without_limit(paper):
    sat = simulate(
        paper.with_changes(final_time=0.5, control={"torque_limit": 10.0}).setups(["tntsm"])[0]
    )
    assert sat.meta["saturated_fraction"] > 0 and compute_metrics(sat)["status"] == "saturated"
    assert np.max(np.abs(sat.torque)) <= 10.0
    free = simulate(paper.with_changes(final_time=0.5).setups(["tntsm"])[0])
    assert free.meta["saturated_fraction"] == 0.0 and compute_metrics(free)["status"] == "ok"


def test_metrics_that_overflow_are_none_never_inf(paper):
    r = simulate(paper.with_changes(final_time=0.05).setups(["ntsm"])[0])
    data = r.data.copy()
    data[3, 12] = 1e200  # a held torque whose square overflows
    from smctrack import Result

    big = Result(t=r.t, data=data, ref=r.ref, controller=r.controller, label=r.label, meta=r.meta)
    m = compute_metrics(big)
    assert m["isv_r"] is None and m["peak_abs_torque"] == 1e200
    assert m["iae_u"] is not None and math.isfinite(m["iae_u"])
    json.dumps(m, allow_nan=False)


def test_json_never_contains_nan(tmp_path):
    obj = {"a": math.nan, "b": [math.inf, 1.0, -math.inf], "c": {"d": (2.0, math.nan)}, "e": "x"}
    assert json_safe(obj) == {"a": None, "b": [None, 1.0, None], "c": {"d": [2.0, None]}, "e": "x"}
    p = atomic_write_json(tmp_path / "m.json", obj)
    text = p.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text)["b"] == [None, 1.0, None]


def _strict_json(path):
    def no_constants(name):
        raise AssertionError(f"{path} holds {name}")

    return json.loads(Path(path).read_text(), parse_constant=no_constants)


@pytest.fixture(scope="module")
def diverging_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("div") / "div.toml"
    f.write_text(
        H
        + "final_time = 0.5\n[control]\nperiod = 0.01\nstate_bound = 1e3\n"
        + "".join(
            f'[controllers.{k}]\neta = 200.0\nkappa = 0.0\nswitching = "sat"\n'
            for k in ("ntsm", "nftsm", "tntsm")
        )
    )
    return f


def test_cli_simulate_diverged_run_is_reported_not_a_traceback(runner, tmp_path, diverging_file):
    out = tmp_path / "o"
    res = runner.invoke(
        main, ["simulate", str(diverging_file), "--out", str(out), "--no-figures", "--signals"]
    )
    assert res.exit_code == 3 and "Traceback" not in res.output, res.output  # finished, diverged
    assert isinstance(res.exception, SystemExit)  # (click's exit, no error)
    warnings = [ln for ln in res.output.splitlines() if ln.startswith("warning: ")]
    assert len(warnings) == 3
    assert warnings[0] == (
        "warning: ntsm: diverged at t = 0.02 s (state non-finite or beyond "
        "control.state_bound = 1000); its metrics are null"
    )
    doc = _strict_json(out / "metrics.json")
    for m in doc["controllers"].values():
        assert m["status"] == "diverged" and m["t_stop"] > 0 and m["iae_u"] is None
    assert (out / "signals_ntsm.npz").is_file()


def test_cli_reproduce_diverged_run_claims_inconclusive_all_files_atomic(
    runner, tmp_path, monkeypatch, diverging_file
):
    """reproduce on runs that diverge: no traceback, clear warnings, null metrics, inconclusive
    claims -- and every file it writes (figures, npz, json, md) goes through the atomic writer."""
    written = []
    real = smctrack.output.io.atomic_write_bytes

    def spy(path, data):
        written.append(Path(path).name)
        return real(path, data)

    monkeypatch.setattr(smctrack.output.io, "atomic_write_bytes", spy)
    # figures in this process (forked figure workers would write through the spy unseen)
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    out = tmp_path / "o"
    res = runner.invoke(
        main,
        [
            "reproduce",
            "--scenario",
            str(diverging_file),
            "--out",
            str(out),
            "--no-sensitivity",
            "--signals",
        ],
    )
    assert res.exit_code == 3 and isinstance(res.exception, SystemExit), res.output  # diverged
    assert (
        "warning: tntsm: diverged at t = 0.05 s (state non-finite or beyond "
        "control.state_bound = 1000); its metrics are null; the claims are inconclusive"
    ) in res.output.splitlines()
    claims = _strict_json(out / "claims.json")["claims"]
    assert [c["verdict"] for c in claims] == ["inconclusive"]
    assert claims[0]["evidence"]["t_stop_s"]["ntsm"] == pytest.approx(0.02)
    assert "n/a" in (out / "table.md").read_text()
    assert _strict_json(out / "metrics.json")["controllers"]["nftsm"]["iae_w"] is None
    # (smctrack's bookkeeping of the folder, docs/outputs.md, is written by smctrack.output.outdir)
    on_disk = sorted(
        p.name for p in out.iterdir() if p.name not in (".smctrack.json", ".smctrack.lock")
    )
    assert on_disk == sorted(written) and len(on_disk) >= 14, (on_disk, written)
    assert {"signals_tntsm.npz", "fig6_torques.png", "report.md"} <= set(on_disk)
    assert all((out / n).stat().st_size > 0 for n in on_disk)


def test_cli_reports_saturation(runner, tmp_path, paper):
    f = _bad_file(
        tmp_path,
        dump_scenario(paper.with_changes(final_time=0.2, control={"torque_limit": 10.0})),
        "sat.toml",
    )
    res = runner.invoke(main, ["simulate", str(f), "--out", str(tmp_path / "o"), "--no-figures"])
    assert res.exit_code == 0
    assert "warning: ntsm: hit the torque limit (10 N m) during the run" in res.output
    doc = _strict_json(tmp_path / "o" / "metrics.json")
    assert {m["status"] for m in doc["controllers"].values()} == {"saturated"}


# --------------------------------------------------------------------------------------------
# atomic outputs


def _temps(folder: Path) -> list[Path]:
    return sorted(folder.glob(".*.tmp"))


class _Boom(Exception):
    pass


def _half_writer(monkeypatch, exc=_Boom):
    """Make every file written by smctrack.output.io stop half-way with ``exc``."""
    real = os.fdopen

    class Half:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.fh.close()

        def write(self, data):
            self.fh.write(data[: len(data) // 2])
            self.fh.flush()
            raise exc("interrupted mid-write")

    monkeypatch.setattr(
        smctrack.output.io.os, "fdopen", lambda fd, mode, **kw: Half(real(fd, mode, **kw))
    )


@pytest.mark.parametrize("exc", [_Boom, KeyboardInterrupt, OSError])
def test_interrupted_write_keeps_the_old_file_and_no_temp(tmp_path, monkeypatch, exc):
    target = tmp_path / "metrics.json"
    atomic_write_json(target, {"old": 1})
    before = target.read_bytes()
    _half_writer(monkeypatch, exc)
    with pytest.raises(exc):
        atomic_write_json(target, {"new": list(range(1000))})
    assert target.read_bytes() == before
    assert _temps(tmp_path) == []
    monkeypatch.undo()
    atomic_write_json(target, {"new": 2})  # rerunning overwrites cleanly
    assert json.loads(target.read_text()) == {"new": 2} and _temps(tmp_path) == []


def test_failed_rename_keeps_the_old_file_and_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "table.md"
    atomic_write_text(target, "old\n")

    def no_rename(src, dst, **kw):
        raise OSError("disk full")

    monkeypatch.setattr(smctrack.output.io.os, "replace", no_rename)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(target, "new\n")
    assert target.read_text() == "old\n" and _temps(tmp_path) == []


def test_new_files_get_the_usual_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        p = atomic_write_bytes(tmp_path / "a.bin", b"x")
        assert p.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0o600
        os.chmod(p, 0o640)
        atomic_write_bytes(p, b"y")
        assert p.stat().st_mode & 0o777 == 0o640  # an existing file keeps its mode
    finally:
        os.umask(old)


def test_result_exports_are_atomic(tmp_path, monkeypatch, paper):
    r = simulate(paper.with_changes(final_time=0.02).setups(["ntsm"])[0])
    csv, npz = r.to_csv(tmp_path / "r.csv"), r.save(tmp_path / "r.npz")
    old_csv, old_npz = csv.read_bytes(), npz.read_bytes()
    _half_writer(monkeypatch)
    with pytest.raises(_Boom):
        r.to_csv(csv, every=2)
    with pytest.raises(_Boom):
        r.save(npz)
    assert csv.read_bytes() == old_csv and npz.read_bytes() == old_npz
    assert _temps(tmp_path) == []


def test_cli_interrupted_rerun_keeps_old_metrics_then_overwrites_cleanly(
    runner, tmp_path, monkeypatch, paper
):
    short = _bad_file(tmp_path, dump_scenario(paper.with_changes(final_time=0.1)), "a.toml")
    longer = _bad_file(tmp_path, dump_scenario(paper.with_changes(final_time=0.2)), "b.toml")
    out = tmp_path / "o"
    assert (
        runner.invoke(main, ["simulate", str(short), "--out", str(out), "--no-figures"]).exit_code
        == 0
    )
    before = (out / "metrics.json").read_bytes()
    # a rerun of the same job whose writes fail: the old file stays whole, no temporary file
    _half_writer(monkeypatch, OSError)
    res = runner.invoke(main, ["simulate", str(short), "--out", str(out), "--no-figures"])
    assert res.exit_code == 1 and isinstance(res.exception, SystemExit)
    assert res.output.splitlines()[-1] == ("error: cannot write the outputs: interrupted mid-write")
    assert (out / "metrics.json").read_bytes() == before and _temps(out) == []
    monkeypatch.undo()
    # another job needs --overwrite (docs/outputs.md), then replaces the old one cleanly
    res = runner.invoke(main, ["simulate", str(longer), "--out", str(out), "--no-figures"])
    assert res.exit_code == 2 and (out / "metrics.json").read_bytes() == before
    res = runner.invoke(
        main, ["simulate", str(longer), "--out", str(out), "--no-figures", "--overwrite"]
    )
    assert res.exit_code == 0
    assert _strict_json(out / "metrics.json")["final_time"] == 0.2 and _temps(out) == []
    assert not (out / "INCOMPLETE").exists()


def test_scenario_model_is_frozen(paper):
    with pytest.raises(ValidationError, match="frozen"):
        paper.final_time = 1.0  # type: ignore[misc]
    assert isinstance(paper, Scenario)


def test_disk_full_names_the_file(tmp_path, monkeypatch):
    import errno

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(smctrack.output.io.os, "replace", full)
    with pytest.raises(OSError) as exc:
        atomic_write_text(tmp_path / "table.md", "x")
    assert exc.value.filename == str(tmp_path / "table.md") and _temps(tmp_path) == []
