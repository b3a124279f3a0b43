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

import math
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import smctrack
from smctrack import ScenarioError, dump_scenario, load_scenario, loads_scenario
from smctrack.cli import main

BASE = (Path(smctrack.__file__).parent / "scenarios" / "paper.toml").read_text()
CORPUS = sorted((Path(__file__).parent / "fuzz_corpus").glob("*.toml"))
N_FILES = 5000
SEED = 20240604
SOURCE = "fuzz.toml"

VALUES = [
    '"text"', '""', "true", "false", "0", "-0", "1", "-1", "3", "5", "7", "2", "0.0", "-0.0",
    "1e308", "-1e308", "1e400", "-1e400", "1e-308", "5e-324", "1e-320", "nan", "+nan", "-nan",
    "inf", "+inf", "-inf", "9223372036854775807", "-9223372036854775808",
    "123456789012345678901234567890", "1" + "0" * 400, "0x7fffffff", "0o17", "0b101", "1_000",
    "1e5", "1e-9", "[1, 2]", "[]", "{}", "{ a = 1 }", "[[1], [2]]", "1979-05-27T07:32:00Z",
    "1979-05-27", "07:32:00", '"\u00e9\u4e2d\U0001F600"', "'''multi\nline'''", '"a\\nb"',
    '"\\u0000"', '"sign"', '"sat"', '"tanh"', '"ntsm"', '"wheel"', '"right"', "3.5", "0.5",
]
UNICODE = ["\u00e9", "\u4e2d", "\U0001F600", "\u200b", "\u202e", "\u0301", "\ufeff", "\x00",
           "\x07", "\x1b", "\u2028", "\x85", "\r", "\t", "\\", '"', "'", "=", "[", "]", "#",
           "\ud800"]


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
    if op == 0 and len(lines) > 1:                       # delete a line
        del lines[int(rng.integers(len(lines)))]
    elif op == 1 and keys:                               # delete a key
        del lines[_pick(rng, keys)]
    elif op in (2, 3) and keys:                          # type swap / odd value
        i = _pick(rng, keys)
        key = lines[i].split("=", 1)[0]
        lines[i] = f"{key}= {_pick(rng, VALUES)}"
    elif op == 4 and keys:                               # huge / tiny / negated numbers
        i = _pick(rng, keys)
        key, val = lines[i].split("=", 1)
        num = re.search(r"-?\d+(\.\d+)?([eE][-+]?\d+)?", val)
        if num:
            x = float(num.group())
            k = int(rng.integers(-400, 401))
            new = _pick(rng, [f"{x}e{k}", f"{-x!r}", f"{x * 10.0 ** min(k, 300)!r}",
                              str(int(rng.integers(-(2**62), 2**62)))])
            lines[i] = f"{key}= {new}"
    elif op == 5 and keys:                               # random float bit pattern
        i = _pick(rng, keys)
        key = lines[i].split("=", 1)[0]
        x = float(np.frombuffer(rng.bytes(8), dtype=np.float64)[0])
        lines[i] = f"{key}= {x!r}"
    elif op == 6:                                        # unicode / control characters
        s = "\n".join(lines)
        pos = int(rng.integers(len(s) + 1))
        return s[:pos] + _pick(rng, UNICODE) + s[pos:]
    elif op == 7:                                        # truncation
        s = "\n".join(lines)
        return s[: int(rng.integers(len(s) + 1))]
    elif op == 8 and lines:                              # duplicated line or table header
        pool = _pick(rng, [list(range(len(lines))), _header_lines(lines) or [0]])
        i = _pick(rng, pool)
        lines.insert(int(rng.integers(len(lines) + 1)), lines[i])
    elif op == 9 and keys:                               # renamed key (typo)
        i = _pick(rng, keys)
        key, val = lines[i].split("=", 1)
        k = key.strip()
        if len(k) > 1:
            j = int(rng.integers(len(k)))
            k = _pick(rng, [k[:j] + k[j + 1:], k[:j] + "x" + k[j:], k.upper(), k + "_"])
        lines[i] = f"{k} ={val}"
    elif op == 10:                                       # renamed / broken table header
        heads = _header_lines(lines)
        if heads:
            i = _pick(rng, heads)
            lines[i] = _pick(rng, ["[robt]", "[controllers]", "[controllers.ntsm.extra]",
                                   "[disturbance.pulses]", "[[robot]]", "[reference]",
                                   "[controllers.nftsm]", "[[disturbance.pulses]]", "[]",
                                   "[initial", "[controllers.\"\u00e9\"]"])
    elif op == 11 and lines:                             # move a line to another table
        i = int(rng.integers(len(lines)))
        ln = lines.pop(i)
        lines.insert(int(rng.integers(len(lines) + 1)), ln)
    elif op == 12:                                       # random bytes (as latin-1 text)
        s = "\n".join(lines)
        pos = int(rng.integers(len(s) + 1))
        junk = rng.bytes(int(rng.integers(1, 16))).decode("latin-1")
        return s[:pos] + junk + s[pos + int(rng.integers(0, 8)):]
    else:                                                # inject an unknown key or kind
        pos = int(rng.integers(len(lines) + 1))
        lines.insert(pos, _pick(rng, ["foo = 1", 'kind = "bar"', "theta = 3.0", "mu = 1.0",
                                      'kind = "tntsm"', "torque_limit = 0", "p = 9", "q = 7",
                                      "gamma = 1.0", "d = 0.0", "singular_floor = 0"]))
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
    return m.group(1)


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
