"""Fuzzing the scenario loader: mutated copies of ``scenarios/paper.toml`` either load or raise
:class:`ScenarioError` with one printable line per problem -- never any other exception.

The mutations (seeded ``numpy.random.Generator``, 1-3 per file): deleted lines and keys, values
swapped for other TOML types, huge / tiny / NaN / infinite numbers, random float bit patterns,
unicode and control characters, truncation, duplicated lines and tables, renamed keys and
tables, moved lines and random bytes (some files are written to disk and read back as bytes, so
invalid UTF-8 is covered too).  A sample goes through the CLI.  Interesting cases are kept in
``tests/fuzz_corpus`` (each states the error it must give, or that it loads).
"""

from __future__ import annotations

import io
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.interpolate import CubicSpline

import smctrack
from smctrack import CONTROLLERS, ScenarioError, dump_scenario, load_scenario, loads_scenario
from smctrack.cli import main
from smctrack.engine.result import SIGNAL_COLUMNS, Result, ResultFileError
from smctrack.model.reference import read_path_csv
from smctrack.output.animate import geometry_of
from smctrack.studies.compare import slug
from smctrack.studies.reproduce import write_run_outputs

BASE = (Path(smctrack.__file__).parent / "scenarios" / "paper.toml").read_text()
CORPUS = sorted((Path(__file__).parent / "fuzz_corpus").glob("*.toml"))
N_FILES = 5000
SEED = 20240604
SOURCE = "fuzz.toml"

VALUES = [
    '"text"',
    '""',
    "true",
    "false",
    "0",
    "-0",
    "1",
    "-1",
    "3",
    "5",
    "7",
    "2",
    "0.0",
    "-0.0",
    "1e308",
    "-1e308",
    "1e400",
    "-1e400",
    "1e-308",
    "5e-324",
    "1e-320",
    "nan",
    "+nan",
    "-nan",
    "inf",
    "+inf",
    "-inf",
    "9223372036854775807",
    "-9223372036854775808",
    "123456789012345678901234567890",
    "1" + "0" * 400,
    "0x7fffffff",
    "0o17",
    "0b101",
    "1_000",
    "1e5",
    "1e-9",
    "[1, 2]",
    "[]",
    "{}",
    "{ a = 1 }",
    "[[1], [2]]",
    "1979-05-27T07:32:00Z",
    "1979-05-27",
    "07:32:00",
    '"\u00e9\u4e2d\U0001f600"',
    "'''multi\nline'''",
    '"a\\nb"',
    '"\\u0000"',
    '"sign"',
    '"sat"',
    '"tanh"',
    '"ntsm"',
    '"wheel"',
    '"right"',
    "3.5",
    "0.5",
]
UNICODE = [
    "\u00e9",
    "\u4e2d",
    "\U0001f600",
    "\u200b",
    "\u202e",
    "\u0301",
    "\ufeff",
    "\x00",
    "\x07",
    "\x1b",
    "\u2028",
    "\x85",
    "\r",
    "\t",
    "\\",
    '"',
    "'",
    "=",
    "[",
    "]",
    "#",
    "\ud800",
]


def _key_lines(lines):
    return [i for i, ln in enumerate(lines) if re.match(r"\s*[\w\".-]+\s*=", ln)]


def _header_lines(lines):
    return [i for i, ln in enumerate(lines) if ln.lstrip().startswith("[")]


def _pick(rng, seq):
    return seq[int(rng.integers(len(seq)))]


def mutate(rng: np.random.Generator, text: str) -> str:
    """One random mutation of TOML text."""
    lines = text.split("\n")
    op = int(rng.integers(14))
    keys = _key_lines(lines)
    if op == 0 and len(lines) > 1:  # delete a line
        del lines[int(rng.integers(len(lines)))]
    elif op == 1 and keys:  # delete a key
        del lines[_pick(rng, keys)]
    elif op in (2, 3) and keys:  # type swap / odd value
        i = _pick(rng, keys)
        key = lines[i].split("=", 1)[0]
        lines[i] = f"{key}= {_pick(rng, VALUES)}"
    elif op == 4 and keys:  # huge / tiny / negated numbers
        i = _pick(rng, keys)
        key, val = lines[i].split("=", 1)
        num = re.search(r"-?\d+(\.\d+)?([eE][-+]?\d+)?", val)
        if num:
            x = float(num.group())
            k = int(rng.integers(-400, 401))
            new = _pick(
                rng,
                [
                    f"{x}e{k}",
                    f"{-x!r}",
                    f"{x * 10.0 ** min(k, 300)!r}",
                    str(int(rng.integers(-(2**62), 2**62))),
                ],
            )
            lines[i] = f"{key}= {new}"
    elif op == 5 and keys:  # random float bit pattern
        i = _pick(rng, keys)
        key = lines[i].split("=", 1)[0]
        x = float(np.frombuffer(rng.bytes(8), dtype=np.float64)[0])
        lines[i] = f"{key}= {x!r}"
    elif op == 6:  # unicode / control characters
        s = "\n".join(lines)
        pos = int(rng.integers(len(s) + 1))
        return s[:pos] + _pick(rng, UNICODE) + s[pos:]
    elif op == 7:  # truncation
        s = "\n".join(lines)
        return s[: int(rng.integers(len(s) + 1))]
    elif op == 8 and lines:  # duplicated line or table header
        pool = _pick(rng, [list(range(len(lines))), _header_lines(lines) or [0]])
        i = _pick(rng, pool)
        lines.insert(int(rng.integers(len(lines) + 1)), lines[i])
    elif op == 9 and keys:  # renamed key (typo)
        i = _pick(rng, keys)
        key, val = lines[i].split("=", 1)
        k = key.strip()
        if len(k) > 1:
            j = int(rng.integers(len(k)))
            k = _pick(rng, [k[:j] + k[j + 1 :], k[:j] + "x" + k[j:], k.upper(), k + "_"])
        lines[i] = f"{k} ={val}"
    elif op == 10:  # renamed / broken table header
        heads = _header_lines(lines)
        if heads:
            i = _pick(rng, heads)
            lines[i] = _pick(
                rng,
                [
                    "[robt]",
                    "[controllers]",
                    "[controllers.ntsm.extra]",
                    "[disturbance.pulses]",
                    "[[robot]]",
                    "[reference]",
                    "[controllers.nftsm]",
                    "[[disturbance.pulses]]",
                    "[]",
                    "[initial",
                    '[controllers."\u00e9"]',
                ],
            )
    elif op == 11 and lines:  # move a line to another table
        i = int(rng.integers(len(lines)))
        ln = lines.pop(i)
        lines.insert(int(rng.integers(len(lines) + 1)), ln)
    elif op == 12:  # random bytes (as latin-1 text)
        s = "\n".join(lines)
        pos = int(rng.integers(len(s) + 1))
        junk = rng.bytes(int(rng.integers(1, 16))).decode("latin-1")
        return s[:pos] + junk + s[pos + int(rng.integers(0, 8)) :]
    else:  # inject an unknown key or kind
        pos = int(rng.integers(len(lines) + 1))
        lines.insert(
            pos,
            _pick(
                rng,
                [
                    "foo = 1",
                    'kind = "bar"',
                    "theta = 3.0",
                    "mu = 1.0",
                    'kind = "tntsm"',
                    "torque_limit = 0",
                    "p = 9",
                    "q = 7",
                    "gamma = 1.0",
                    "d = 0.0",
                    "singular_floor = 0",
                ],
            ),
        )
    return "\n".join(lines)


def _finite_everywhere(obj) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite_everywhere(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return all(_finite_everywhere(v) for v in obj)
    return True


def _check_error(exc: ScenarioError, source: str) -> None:
    assert exc.lines, "a ScenarioError must have at least one line"
    for ln in exc.lines:
        assert isinstance(ln, str) and ln.startswith(f"{source}: "), ln
        assert ln.isprintable() and len(ln) <= 400, repr(ln)  # one line: no \n, \r, \u2028 ...


def _outcome(load, source: str):
    """'ok' or 'error'; raises AssertionError on any other exception or a bad result."""
    try:
        sc = load()
    except ScenarioError as exc:
        _check_error(exc, source)
        return "error"
    assert _finite_everywhere(sc.model_dump()), "a loaded scenario holds a non-finite number"
    assert loads_scenario(dump_scenario(sc)) == sc, "round trip of a loaded scenario"
    return "ok"


def test_fuzz_loader_only_raises_scenario_error(tmp_path):
    rng = np.random.default_rng(SEED)
    counts = {"ok": 0, "error": 0}
    unexpected = []
    for k in range(N_FILES):
        text = BASE
        for _ in range(int(rng.integers(1, 4))):
            text = mutate(rng, text)
        as_file = k % 10 == 0
        try:
            if as_file:  # through the file reader, some with invalid UTF-8 bytes
                data = text.encode("utf-8", "surrogatepass")
                if rng.random() < 0.5:
                    pos = int(rng.integers(len(data) + 1))
                    data = data[:pos] + rng.bytes(int(rng.integers(1, 8))) + data[pos:]
                f = tmp_path / f"m{k}.toml"
                f.write_bytes(data)
                counts[_outcome(lambda f=f: load_scenario(f), str(f))] += 1
            else:
                counts[_outcome(lambda t=text: loads_scenario(t, SOURCE), SOURCE)] += 1
        except Exception as exc:  # noqa: BLE001 - the point of the test
            unexpected.append((k, f"{type(exc).__name__}: {exc}"[:300], text[:2000]))
    assert not unexpected, f"{len(unexpected)} unexpected exceptions, first: {unexpected[:3]}"
    assert sum(counts.values()) == N_FILES
    # the mutations reach both outcomes in substantial numbers
    assert counts["error"] > 0.4 * N_FILES and counts["ok"] > 0.05 * N_FILES, counts


def test_fuzz_sample_through_the_cli(tmp_path):
    """Invalid files: exit 2, one 'error:' line per problem, no output folder; valid: exit 0."""
    rng = np.random.default_rng(SEED + 1)
    runner = CliRunner()
    bad = good = 0
    while bad < 60 or good < 2:
        text = BASE
        for _ in range(int(rng.integers(1, 4))):
            text = mutate(rng, text)
        try:
            sc = loads_scenario(text)
        except ScenarioError:
            sc = None
        if sc is not None and (good >= 2 or sc.final_time / sc.control.period > 40_000):
            continue  # keep the sample fast: few and short simulations
        if sc is None and bad >= 60:
            continue
        f = tmp_path / f"case{bad + good}.toml"
        f.write_text(text, encoding="utf-8", errors="surrogatepass")
        out = tmp_path / f"out{bad + good}"
        res = runner.invoke(main, ["simulate", str(f), "--out", str(out), "--no-figures"])
        assert res.exception is None or isinstance(res.exception, SystemExit), res.output
        if sc is None:
            bad += 1
            assert res.exit_code == 2, res.output
            lines = [ln for ln in res.output.splitlines() if ln.strip()]
            assert lines and all(ln.startswith(f"error: {f}: ") for ln in lines), res.output
            assert not out.exists()
        else:
            good += 1
            assert res.exit_code == 0, res.output
            assert (out / "metrics.json").is_file()


def _expectation(path: Path) -> str:
    first = path.read_bytes().split(b"\n", 1)[0].decode("utf-8-sig")
    m = re.fullmatch(r"# expect: (.*)", first.strip())
    assert m, f"{path.name}: the first line must be '# expect: <substring>' or '# expect: ok'"
    # {KINDS}: the registered law kinds, as the "must be one of" messages list them
    return m.group(1).replace("{KINDS}", ", ".join(f"'{k}'" for k in CONTROLLERS))


@pytest.mark.parametrize("path", CORPUS, ids=[p.stem for p in CORPUS])
def test_fuzz_corpus_case(path, tmp_path):
    expect = _expectation(path)
    if expect == "ok":
        assert _outcome(lambda: load_scenario(path), str(path)) == "ok"
        return
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    _check_error(exc.value, str(path))
    assert any(expect in ln for ln in exc.value.lines), exc.value.lines
    # and the CLI prints exactly those lines, exits 2 and writes nothing
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["simulate", str(path), "--out", str(out)])
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit)
    assert res.output.splitlines() == [f"error: {ln}" for ln in exc.value.lines]
    assert not out.exists()


def test_fuzz_corpus_is_present():
    assert len(CORPUS) >= 20


# --------------------------------------------------------------------------------------------
# names that become file names: mutated labels, trajectory names and scenario names, through
# loading and then through the file naming of the outputs (signals_LABEL.npz, paths_NAME.png)

N_NAMES = 2000
NAME_SEEDS = [
    "ntsm",
    "tntsm",
    "eight",
    "a.b",
    "x-1_y",
    "reference",
    "..",
    "../../victim",
    "/abs/path",
    "a/b",
    "a\\b",
    "a b",
    ".hidden",
    "C:",
    "nul",
    "CON",
    "A",
    "\u00e9",
    "x" * 64,
]
NAME_CHARS = [
    "/",
    "\\",
    ".",
    "..",
    "\x00",
    " ",
    ":",
    "*",
    "?",
    "\n",
    "\u202e",
    "\u00e9",
    "\U0001f600",
    "\u2028",
    "~",
    "$",
    "-",
    "_",
    "a",
    "Z",
    "9",
    "%2e",
    "\t",
    "'",
]


def mutate_name(rng: np.random.Generator) -> str:
    name = _pick(rng, NAME_SEEDS)
    for _ in range(int(rng.integers(0, 4))):
        op, pos = int(rng.integers(6)), int(rng.integers(len(name) + 1))
        if op == 0:
            name = name[:pos] + _pick(rng, NAME_CHARS) + name[pos:]
        elif op == 1 and name:
            name = name[:pos] + name[pos + 1 :]
        elif op == 2:
            name = name.swapcase()
        elif op == 3:
            name = name * int(rng.integers(2, 40))
        elif op == 4:
            name = _pick(rng, ["../", "/", "./", "~/", ""]) + name
        else:
            name = name + _pick(rng, ["/..", ".", "/", ".npz", "\x00", ""])
    return name


def _toml_string(s: str) -> str:
    """``s`` as a TOML basic string (JSON escapes are TOML escapes for these characters)."""
    return json.dumps(s)


def _fake_result(label: str) -> Result:
    t = np.linspace(0.0, 0.01, 11)
    return Result(
        t=t,
        data=np.zeros((t.size, len(SIGNAL_COLUMNS))),
        ref=np.zeros((t.size, 9)),
        controller="ntsm",
        label=label,
    )


def test_fuzz_names_never_write_outside_the_output_folder(tmp_path):
    rng = np.random.default_rng(SEED + 2)
    root = tmp_path / "root"
    root.mkdir()
    counts = {"ok": 0, "error": 0}
    unexpected = []
    for k in range(N_NAMES):
        label, traj, name = (
            mutate_name(rng) if rng.random() < 0.5 else safe for safe in ("ntsm", "eight", "x")
        )
        text = (
            f"name = {_toml_string(name)}\nfinal_time = 0.01\n"
            f'[controllers.{_toml_string(label)}]\nkind = "ntsm"\n'
            f'[trajectories.{_toml_string(traj)}]\nkind = "line"\n'
        )
        out = root / "o"
        try:
            try:
                sc = loads_scenario(text, SOURCE)
            except ScenarioError as exc:
                _check_error(exc, SOURCE)
                counts["error"] += 1
                continue
            counts["ok"] += 1
            files = write_run_outputs(
                sc, {lab: _fake_result(lab) for lab in sc.controllers}, out, signals=True
            )
            files += [out / f"paths_{slug(n)}.png" for n in sc.trajectories]
            for f in files:
                assert f.resolve().parent == out.resolve(), f
            assert sorted(p.name for p in root.iterdir()) == ["o"]
            assert all(p.parent == out for p in out.rglob("*")), list(out.rglob("*"))
        except Exception as exc:  # noqa: BLE001 - the point of the test
            unexpected.append((k, f"{type(exc).__name__}: {exc}"[:300], text[:500]))
        finally:
            shutil.rmtree(out, ignore_errors=True)
    assert not unexpected, f"{len(unexpected)} unexpected, first: {unexpected[:3]}"
    assert sorted(root.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["root"]
    assert counts["ok"] > 0.05 * N_NAMES and counts["error"] > 0.4 * N_NAMES, counts


# --------------------------------------------------------------------------------------------
# CSV path files: mutated copies of a valid file either load or raise one-line ValueErrors

N_CSV = 2000
CSV_BASE = "t,x,y\n" + "".join(
    f"{i},{0.2 * i:.6f},{0.5 + 0.1 * math.sin(i):.6f}\n" for i in range(12)
)
CSV_VALUES = [
    "nan",
    "inf",
    "-inf",
    "",
    " ",
    "1e999",
    "-0",
    "0x10",
    "1_0",
    "abc",
    '"1"',
    '"',
    "1,2",
    "\x00",
    "\u00e9",
    "1e-320",
    "5e-324",
    "#",
    "t",
    "\ufeff1",
    "1.5.2",
    "--1",
    "1e308",
    "-1e308",
    "1e10",
    "1e-10",
]


def mutate_csv(rng: np.random.Generator, raw: bytes) -> bytes:
    """One random mutation of CSV bytes (invalid UTF-8 passes through as it is)."""
    lines = raw.decode("utf-8", "surrogateescape").split("\n")
    op = int(rng.integers(10))
    if op == 0 and len(lines) > 1:  # delete a line (maybe the header)
        del lines[int(rng.integers(len(lines)))]
    elif op == 1:  # a cell swapped for an odd value
        i = int(rng.integers(len(lines)))
        cells = lines[i].split(",")
        cells[int(rng.integers(len(cells)))] = _pick(rng, CSV_VALUES)
        lines[i] = ",".join(cells)
    elif op == 2:  # duplicated or moved line
        i, j = int(rng.integers(len(lines))), int(rng.integers(len(lines) + 1))
        lines.insert(j, lines[i] if rng.random() < 0.5 else lines.pop(i))
    elif op == 3:  # ragged rows
        i = int(rng.integers(len(lines)))
        lines[i] = lines[i] + ",1" if rng.random() < 0.5 else lines[i].rsplit(",", 1)[0]
    elif op == 4:  # header variants
        lines[0] = _pick(
            rng,
            [
                "x,y,t",
                "T, X, Y",
                "t,x",
                "t,t,x,y",
                "a,b,c",
                "# t,x,y",
                "\ufefft,x,y",
                "t;x;y",
                '"t","x","y"',
                "",
            ],
        )
    elif op == 5:  # truncation
        s = "\n".join(lines)
        return s[: int(rng.integers(len(s) + 1))].encode("utf-8", "surrogateescape")
    elif op == 6:  # random bytes (invalid UTF-8 too)
        b = "\n".join(lines).encode("utf-8", "surrogateescape")
        pos = int(rng.integers(len(b) + 1))
        return b[:pos] + rng.bytes(int(rng.integers(1, 12))) + b[pos:]
    elif op == 7:  # line endings and a BOM
        s = "\n".join(lines).replace("\n", _pick(rng, ["\r\n", "\r", "\n\n", "\u2028"]))
        bom = b"\xef\xbb\xbf" if rng.random() < 0.5 else b""
        return bom + s.encode("utf-8", "surrogateescape")
    elif op == 8:  # a huge field, now and then
        if rng.random() < 0.05 and len(lines) > 1:
            i = 1 + int(rng.integers(len(lines) - 1))
            lines[i] = lines[i] + "1" * 140_000
        else:
            lines = lines[:1] + lines[1:][::-1]  # decreasing times
    else:  # an unterminated quote
        i = int(rng.integers(len(lines)))
        lines[i] = '"' + lines[i]
    return "\n".join(lines).encode("utf-8", "surrogateescape")


def test_fuzz_csv_path_files(tmp_path):
    rng = np.random.default_rng(SEED + 3)
    f = tmp_path / "p.csv"
    counts = {"ok": 0, "error": 0}
    unexpected = []
    for k in range(N_CSV):
        raw = CSV_BASE.encode()
        for _ in range(int(rng.integers(1, 4))):
            raw = mutate_csv(rng, raw)
        f.write_bytes(raw)
        try:
            try:
                rows = read_path_csv(f)
            except ValueError as exc:
                msg = str(exc)
                assert msg.startswith(f"{f}: ") and msg.isprintable() and len(msg) < 400, msg
                counts["error"] += 1
                continue
            counts["ok"] += 1
            assert rows.ndim == 2 and rows.shape[1] == 3 and rows.shape[0] >= 2
            assert np.all(np.isfinite(rows)) and np.all(np.diff(rows[:, 0]) > 0)
            with np.errstate(all="raise"):  # the spline of an accepted file is finite
                sp = CubicSpline(rows[:, 0], rows[:, 1:], axis=0, bc_type="natural")
                assert np.all(np.isfinite(sp.c))
        except Exception as exc:  # noqa: BLE001 - the point of the test
            unexpected.append((k, f"{type(exc).__name__}: {exc}"[:300], raw[:300]))
    assert not unexpected, f"{len(unexpected)} unexpected, first: {unexpected[:3]}"
    assert counts["ok"] > 0.1 * N_CSV and counts["error"] > 0.3 * N_CSV, counts


def test_fuzz_csv_sample_through_the_scenario_loader(tmp_path):
    """Every 20th mutated file as a scenario's trajectory: ScenarioError lines name the
    scenario file first."""
    rng = np.random.default_rng(SEED + 4)
    s = tmp_path / "s.toml"
    s.write_text(
        'name = "x"\nfinal_time = 5.0\n[controllers.ntsm]\n'
        '[trajectories.logged]\nkind = "csv"\nfile = "p.csv"\n'
    )
    for _ in range(100):
        raw = CSV_BASE.encode()
        for _ in range(int(rng.integers(1, 4))):
            raw = mutate_csv(rng, raw)
        (tmp_path / "p.csv").write_bytes(raw)
        _outcome(lambda: load_scenario(s), str(s))


# --------------------------------------------------------------------------------------------
# saved results (.npz) for Result.load / animate: mutated files give ResultFileError only

N_NPZ = 2000


def _npz_bytes(arrays: dict, compressed: bool) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def _npz_arrays(rng: np.random.Generator) -> dict:
    n = int(rng.integers(2, 6))
    header = {"controller": "ntsm", "label": "ntsm", "status": "ok", "t_stop": None, "meta": {}}
    arrays = {
        "t": np.linspace(0.0, 1.0, n),
        "data": np.zeros((n, len(SIGNAL_COLUMNS))),
        "ref": np.zeros((n, 9)),
    }
    op = int(rng.integers(8))
    key = _pick(rng, ["t", "data", "ref"])
    if op == 0:  # another dtype
        arrays[key] = arrays[key].astype(
            _pick(rng, [np.int64, np.float32, ">f8", np.complex128, bool, "U3"])
        )
    elif op == 1:  # another shape
        arrays[key] = np.zeros(_pick(rng, [(n,), (n, 3), (n + 1, 27), (0,), (n, 27, 1), ()]))
    elif op == 2:  # header values and keys
        k = _pick(rng, [*header, "foo"])
        header[k] = _pick(
            rng,
            [
                1,
                None,
                "x",
                [],
                {},
                1e308,
                True,
                "diverged",
                {"robot": 1},
                {"robot": {"d": -1}},
                {"true_d": "x"},
                "\ud800",
                "\x1b[2J",
                "x" * 300,
            ],
        )
    elif op == 3:  # header of another type
        return {
            **arrays,
            "header": _pick(
                rng,
                [
                    np.arange(3),
                    np.array(b"{}"),
                    np.array(["{}"]),
                    np.array("[" * 5000),
                    np.array('"x"'),
                ],
            ),
        }
    elif op == 4 and rng.random() < 0.5:  # a missing or an extra member
        arrays.pop(key)
    elif op == 4:
        arrays["extra"] = np.zeros(3)
    elif op == 5:  # non-finite or unordered times
        arrays["t"] = arrays["t"][::-1].copy() if rng.random() < 0.5 else np.full(n, np.nan)
    elif op == 6:  # a non-finite or a huge sample
        k = _pick(rng, ["data", "ref"])
        arrays[k][int(rng.integers(n)), int(rng.integers(arrays[k].shape[1]))] = _pick(
            rng, [np.inf, -np.inf, np.nan, 1e308]
        )
    return {**arrays, "header": np.array(json.dumps(header))}


def mutate_npz(rng: np.random.Generator) -> bytes:
    raw = _npz_bytes(_npz_arrays(rng), compressed=bool(rng.random() < 0.5))
    for _ in range(int(rng.integers(0, 3))):
        op, pos = int(rng.integers(5)), int(rng.integers(len(raw) + 1))
        if op == 0:  # flipped bytes
            raw = raw[:pos] + rng.bytes(int(rng.integers(1, 4))) + raw[pos + 3 :]
        elif op == 1:  # truncation
            raw = raw[:pos]
        elif op == 2:  # inserted junk
            raw = raw[:pos] + rng.bytes(int(rng.integers(1, 64))) + raw[pos:]
        elif op == 3:  # a shape in an .npy header changed
            raw = raw.replace(
                b"'shape': (",
                _pick(
                    rng,
                    [
                        b"'shape': (40000000",
                        b"'shape': (-",
                        b"'shape': (1e3",
                        b"'shape': ((",
                        b"'shape': (9" * 2,
                    ],
                ),
                1,
            )
        else:  # another file altogether
            raw = _pick(rng, [b"", b"PK\x05\x06" + bytes(18), raw[::-1], b"\x93NUMPY" + raw])
    return raw


def test_fuzz_saved_results(tmp_path):
    rng = np.random.default_rng(SEED + 5)
    f = tmp_path / "r.npz"
    counts = {"ok": 0, "error": 0}
    unexpected = []
    for k in range(N_NPZ):
        raw = mutate_npz(rng)
        f.write_bytes(raw)
        try:
            try:
                r = Result.load(f)
            except ResultFileError as exc:
                msg = str(exc)
                assert msg.startswith(f"{f}: not a saved smctrack result: "), msg
                assert msg.isprintable() and len(msg) < 500, msg
                counts["error"] += 1
                continue
            counts["ok"] += 1
            assert r.data.shape == (r.n, len(SIGNAL_COLUMNS)) and r.ref.shape == (r.n, 9)
            assert r.t.dtype == np.float64 and np.all(np.diff(r.t) > 0)
            geometry_of(r)  # what animate reads of the header
        except Exception as exc:  # noqa: BLE001 - the point of the test
            unexpected.append((k, f"{type(exc).__name__}: {exc}"[:300]))
    assert not unexpected, f"{len(unexpected)} unexpected, first: {unexpected[:3]}"
    assert counts["ok"] > 0.05 * N_NPZ and counts["error"] > 0.4 * N_NPZ, counts


# --------------------------------------------------------------------------------------------
# regression files: CSV path files and saved results

CSV_CORPUS = sorted((Path(__file__).parent / "fuzz_corpus" / "csv").glob("*.csv"))
NPZ_DIR = Path(__file__).parent / "fuzz_corpus" / "npz"
NPZ_EXPECT = json.loads((NPZ_DIR / "expect.json").read_text())


@pytest.mark.parametrize("path", CSV_CORPUS, ids=[p.stem for p in CSV_CORPUS])
def test_fuzz_corpus_csv(path):
    expect = _expectation(path)
    if expect == "ok":
        assert read_path_csv(path).shape[1] == 3
        return
    with pytest.raises(ValueError) as exc:
        read_path_csv(path)
    assert str(exc.value).startswith(f"{path}: ") and expect in str(exc.value), str(exc.value)


@pytest.mark.parametrize("name", sorted(NPZ_EXPECT))
def test_fuzz_corpus_npz(name):
    path, expect = NPZ_DIR / name, NPZ_EXPECT[name]
    if expect == "ok":
        assert Result.load(path).n == 5
        return
    with pytest.raises(ResultFileError) as exc:
        Result.load(path)
    assert str(exc.value).startswith(f"{path}: not a saved smctrack result: {expect}"), exc.value


@pytest.mark.parametrize("name", sorted(n for n, e in NPZ_EXPECT.items() if e != "ok"))
def test_fuzz_corpus_npz_through_animate(name, tmp_path):
    """animate on each bad file: exit 2 and Result.load's line, naming the file (a lone
    surrogate in the label gave a matplotlib traceback, an all-inf file 'error: math domain
    error', a 900k-character label drew for 2 minutes)."""
    path = NPZ_DIR / name
    out = tmp_path / "f.png"
    res = CliRunner().invoke(main, ["animate", str(path), "--out", str(out), "--still", "0"])
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit), res.output
    (line,) = res.output.splitlines()
    assert line.startswith(f"error: {path}: not a saved smctrack result: {NPZ_EXPECT[name]}")
    assert not out.exists()


def test_fuzz_corpus_of_every_kind_is_present():
    assert len(CSV_CORPUS) >= 8 and len(NPZ_EXPECT) >= 8
    assert sorted(p.name for p in NPZ_DIR.glob("*.npz")) == sorted(NPZ_EXPECT)
