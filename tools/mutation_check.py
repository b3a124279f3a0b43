"""Mutation check of the law and plant modules: src/smctrack/control/smc.py, model/robot.py and
control/kinematic.py.

Each mutant is one small change of one module's syntax tree:

* ``+`` <-> ``-`` and ``*`` <-> ``/`` (binary operators);
* a unary minus dropped;
* a comparison flipped at its boundary: ``<`` <-> ``<=``, ``>`` <-> ``>=``, ``==`` <-> ``!=``;
* a numeric constant changed: 0 -> 1, 1 -> 0, any other x -> x + 1.

Docstrings, annotations, decorators, ``__all__``, pydantic ``Field(...)`` arguments (the bounds
are checked by the validation tests), the default tuning ranges ``Tunable(...)`` (search-space
settings of ``smctrack tune``, not law or plant behaviour) and ``raise`` statements (error
messages) are not mutated.
Mutants listed in :data:`EQUIVALENT` (changes that cannot alter behaviour, each with its reason)
are reported but not run.

Every mutant is written into a fresh COPY of ``src/smctrack`` in a temporary folder (the real
sources are never touched) and a fast test selection runs against it with ``PYTHONPATH`` at the
copy and a fresh ``SMCTRACK_CACHE_DIR`` / ``NUMBA_CACHE_DIR``: the kernel cache is keyed by a hash
of the kernel sources (:mod:`smctrack.kernel.jitcache`), so a mutant always compiles its own kernels
(about 10-20 s on 2 cores).  The selection is the mutated module's own test file first, then
test_simulate.py and the other two (``pytest -x``: the first failure kills the mutant).  A mutant
whose tests run past ``--timeout`` counts as killed by timeout.  The unmutated copy, in the same
``ast.unparse`` form as the mutants, runs first (the baseline: it must pass, and its time sets
the default timeout).  The mutants run compiled, as shipped: with the kernels compiling in about
10 s per mutant the plain-Python path (``backend="python"``) would save little and would not
see numba's semantics (``error_model="numpy"``: 0/0 is NaN, not an exception).

Usage (by hand only: too slow for CI; about 30 s per surviving mutant on 2 cores)::

    PYTHONPATH=src python tools/mutation_check.py --list            # every mutant, not run
    PYTHONPATH=src python tools/mutation_check.py --sample 60 --seed 1
    PYTHONPATH=src python tools/mutation_check.py --only 'control/smc.py:313:12-19:Div>Mult' [...]
    options: --files control/smc.py model/robot.py  -j 1  --timeout SEC  --tests tests/test_x.py ...
             --tests-dir DIR (the same selection from another copy of tests/, e.g. an old one)

It prints one line per mutant, then the kill rate and the surviving mutants (file:line, the
change, the source line).  Exit status 0 when no mutant survived, 1 when some did, 2 when the
baseline fails or an ``--only`` id is unknown.
"""

from __future__ import annotations

import argparse
import ast
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "smctrack"
MODULES = ("control/smc.py", "model/robot.py", "control/kinematic.py")
OWN_TESTS = {
    "control/smc.py": "tests/test_smc.py",
    "model/robot.py": "tests/test_robot.py",
    "control/kinematic.py": "tests/test_kinematic.py",
}
COMMON_TESTS = ("tests/test_simulate.py",)

_BINOPS = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult}
_CMPOPS = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
}

#: mutants that cannot change behaviour, keyed by (module, enclosing function, the original line
#: without its comment, the node's column in it, the change) so that edits elsewhere keep the
#: key; each with the reason.
#: Found as survivors of this tool's runs and checked by hand.
_REDUNDANT_PQ = (
    "redundant guard: 'q < p < 2 q' on the integers and '1 < p/q < 2' on their "
    "ratio reject the same pairs (p = q and p = 2 q fail both, p = 2 q is even)"
)
_SIG_ZERO = (
    "sig^a(x) at x = 0: both branches give 0 (|0|^a = 0; -0.0 == 0.0 and it is only "
    "added or multiplied); x < 1 instead of x < 0 differs only there"
)
_CODE = "a kernel code is only compared by name; the new value collides with no other code"
_PQ_LINE = "if not (self.q < self.p < 2 * self.q and 1.0 < self.p / self.q < 2.0):"
_SIG_LINE = "return p if x > 0.0 else (-p if x < 0.0 else 0.0)"
_SIGA_LINE = "sig_a = pa if eps2 > 0.0 else (-pa if eps2 < 0.0 else 0.0)"
_PROJ_LINE = "if (dhat <= kin.dhat_min and dd < 0.0) or (dhat >= kin.dhat_max and dd > 0.0):"
EQUIVALENT: dict[tuple[str, str, str, int, str], str] = {
    ("control/smc.py", "", "CTC, LSMC, STA, KINEMATIC = 10, 11, 12, 13", 40, "13>14"): _CODE,
    ("control/smc.py", "", "NTSM, NFTSM, TNTSM = 0, 1, 2", 27, "2>3"): _CODE
    + " (kind <= TNTSM holds too)",
    (
        "control/smc.py",
        "",
        "N_GAINS = 16",
        10,
        "16>17",
    ): "a layout length only: every gain array and offset uses N_GAINS, the 16 named gains "
    "keep their places (one unused entry more)",
    (
        "control/smc.py",
        "",
        'SWITCHING = {"sign": 0, "sat": 1, "tanh": 2}',
        42,
        "2>3",
    ): "_switch takes every code other than 0 (sign) and 1 (sat) as tanh",
    (
        "control/smc.py",
        "_initial_offset",
        "return 0.0",
        11,
        "0.0>1.0",
    ): "s0 of a law other than T-NTSM: only the T-NTSM law reads s0",
    **{
        ("control/smc.py", "_SMCParams._check_pq", _PQ_LINE, col, k): _REDUNDANT_PQ
        for col, k in (
            (16, "Lt>LtE"),
            (16, "Lt>LtE#1"),
            (34, "2>3"),
            (49, "1.0>0.0"),
            (49, "Lt>LtE"),
            (49, "Lt>LtE#1"),
            (73, "2.0>3.0"),
        )
    },
    **{
        ("control/smc.py", f, line, col, k): _SIG_ZERO
        for f, line, cols in (
            ("_sig", _SIG_LINE, (16, 36, 40)),
            ("_surface_term", _SIGA_LINE, (18, 42, 49)),
        )
        for col, k in zip(cols, ("Gt>GtE", "Lt>LtE", "0.0>1.0"), strict=True)
    },
    (
        "control/smc.py",
        "_surface_term",
        "q = ae / pa if pa > 0.0 else 0.0",
        33,
        "0.0>1.0",
    ): "q at pa = 0 (|eps2| = 0 or below 1e-229) is read only as eps2 q (0, or below 1e-229) "
    "and by the floor branch, which |eps2| >= delta never takes there",
    (
        "control/smc.py",
        "_surface_term",
        "sing = q if ae >= fl else g[_G.floor_pow]",
        20,
        "GtE>Gt",
    ): "max(|eps2|, delta)^(1-alpha) is continuous: at |eps2| = delta both branches are "
    "delta^(1-alpha) (to rounding)",
    **{
        (
            "control/kinematic.py",
            "_kinematic",
            _PROJ_LINE,
            col,
            k,
        ): "the projection sets dhat' = 0, which it already is at dd = 0"
        for col, k in ((31, "Lt>LtE"), (68, "Gt>GtE"))
    },
}


@dataclass(frozen=True)
class Mutant:
    """One mutation: ``index`` is the node's position in ``ast.walk`` order of the module."""

    module: str
    index: int
    kind: str  # e.g. "Add>Sub", "USub>del", "Lt>LtE", "0>1"
    line: int
    col: int
    end_col: int
    function: str
    before: str
    after: str

    @property
    def ident(self) -> str:
        return f"{self.module}:{self.line}:{self.col}-{self.end_col}:{self.kind}"


def _skipped_nodes(tree: ast.Module) -> set[int]:
    """ids of nodes that are not mutated (docstrings, annotations, decorators, Field(...)
    bounds, Tunable(...) ranges, raise statements, __all__)."""
    roots: list[ast.AST] = []
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
        ):
            roots.append(body[0])
        if isinstance(node, ast.FunctionDef | ast.ClassDef):
            roots += node.decorator_list
            if isinstance(node, ast.FunctionDef):
                roots += [
                    a.annotation
                    for a in ast.walk(node.args)
                    if isinstance(a, ast.arg) and a.annotation is not None
                ]
                if node.returns is not None:
                    roots.append(node.returns)
        if isinstance(node, ast.AnnAssign):
            roots.append(node.annotation)
        if isinstance(node, ast.Raise | ast.JoinedStr):
            roots.append(node)
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) in ("Field", "Tunable"):
            roots.append(node)
        if isinstance(node, ast.Assign) and any(
            getattr(t, "id", None) == "__all__" for t in node.targets
        ):
            roots.append(node)
    return {id(n) for r in roots for n in ast.walk(r)}


def _functions(tree: ast.Module) -> dict[int, str]:
    """id(node) -> qualified name of the innermost enclosing function or class."""
    owner: dict[int, str] = {}

    def visit(node, name):
        for child in ast.iter_child_nodes(node):
            sub = name
            if isinstance(child, ast.FunctionDef | ast.ClassDef):
                sub = f"{name}.{child.name}" if name else child.name
            owner[id(child)] = sub
            visit(child, sub)

    visit(tree, "")
    return owner


def _mutations(node: ast.AST) -> list[str]:
    """The mutation kinds applicable to ``node``."""
    if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
        return [f"{type(node.op).__name__}>{_BINOPS[type(node.op)].__name__}"]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return ["USub>del"]
    if isinstance(node, ast.Compare):
        return [
            f"{type(op).__name__}>{_CMPOPS[type(op)].__name__}" + (f"#{i}" if i else "")
            for i, op in enumerate(node.ops)
            if type(op) in _CMPOPS
        ]
    if (
        isinstance(node, ast.Constant)
        and isinstance(node.value, int | float)
        and not isinstance(node.value, bool)
    ):
        v = node.value
        new = 1 if v == 0 else (0 if v == 1 else v + 1)
        return [f"{v!r}>{type(v)(new)!r}"]
    return []


def _apply(node: ast.AST, kind: str) -> ast.AST:
    """The mutated replacement of ``node`` (``node`` itself is modified where it can be)."""
    if isinstance(node, ast.BinOp):
        node.op = _BINOPS[type(node.op)]()
        return node
    if isinstance(node, ast.UnaryOp):
        return node.operand
    if isinstance(node, ast.Compare):
        i = int(kind.split("#")[1]) if "#" in kind else 0
        node.ops[i] = _CMPOPS[type(node.ops[i])]()
        return node
    v = node.value
    node.value = type(v)(1 if v == 0 else (0 if v == 1 else v + 1))
    return node


def _mutate_tree(tree: ast.Module, index: int, kind: str) -> ast.AST:
    """Mutate the ``index``-th node of ``tree`` in place; returns the new node."""
    nodes = list(ast.walk(tree))
    target = nodes[index]
    new = _apply(target, kind)
    if new is not target:  # splice the replacement into the parent
        for parent in nodes:
            for field, value in ast.iter_fields(parent):
                if value is target:
                    setattr(parent, field, new)
                elif isinstance(value, list) and any(v is target for v in value):
                    value[[v is target for v in value].index(True)] = new
    return new


def mutants(module: str) -> list[Mutant]:
    """Every mutant of ``src/smctrack/<module>``, in source order."""
    source = (PACKAGE / module).read_text(encoding="utf-8")
    tree = ast.parse(source)
    skip, owner = _skipped_nodes(tree), _functions(tree)
    found = []
    for index, node in enumerate(ast.walk(tree)):
        if id(node) in skip:
            continue
        for kind in _mutations(node):
            before = ast.unparse(node)
            fresh = ast.parse(source)
            new = _mutate_tree(fresh, index, kind)
            found.append(
                Mutant(
                    module,
                    index,
                    kind,
                    node.lineno,
                    node.col_offset,
                    node.end_col_offset,
                    owner.get(id(node), ""),
                    before,
                    ast.unparse(new),
                )
            )
    assert len({m.ident for m in found}) == len(found), "mutant ids must be unique"
    return sorted(found, key=lambda m: (m.line, m.col, m.end_col, m.kind))


def mutated_source(m: Mutant) -> str:
    tree = ast.parse((PACKAGE / m.module).read_text(encoding="utf-8"))
    _mutate_tree(tree, m.index, m.kind)
    return ast.unparse(tree)


def equivalent_reason(m: Mutant) -> str | None:
    return EQUIVALENT.get((m.module, m.function, _line_of(m.module, m.line), m.col, m.kind))


def _line_of(module: str, line: int) -> str:
    """Line ``line`` of ``module`` without its comment and outer blanks."""
    text = (PACKAGE / module).read_text(encoding="utf-8").splitlines()[line - 1]
    return text.split("  #")[0].strip()


@dataclass
class Outcome:
    mutant: Mutant | None
    status: str  # "killed", "timeout", "survived", "baseline-ok", "baseline-failed"
    seconds: float
    detail: str


def _first_failure(output: str) -> str:
    for line in output.splitlines():
        if line.startswith(("FAILED", "ERROR")):
            return line[:160]
    return output.strip().splitlines()[-1][:160] if output.strip() else ""


def run_one(
    m: Mutant | None, tests: list[str], timeout: float, workroot: Path, live: set | None = None
) -> Outcome:
    """Run ``tests`` against a copy of the package with ``m`` applied (None: the baseline);
    the running test process is kept in ``live`` (so that an interrupt can end it)."""
    live = set() if live is None else live
    work = Path(tempfile.mkdtemp(prefix="mut-", dir=workroot))
    try:
        shutil.copytree(
            PACKAGE, work / "src" / "smctrack", ignore=shutil.ignore_patterns("__pycache__")
        )
        if m is not None:
            (work / "src" / "smctrack" / m.module).write_text(mutated_source(m), encoding="utf-8")
        else:  # the baseline runs the same unparsed form the mutants have
            for name in MODULES:
                f = work / "src" / "smctrack" / name
                f.write_text(
                    ast.unparse(ast.parse(f.read_text(encoding="utf-8"))), encoding="utf-8"
                )
        env = {
            **os.environ,
            "PYTHONPATH": str(work / "src"),
            "PYTHONDONTWRITEBYTECODE": "1",
            "SMCTRACK_CACHE_DIR": str(work / "cache"),
            "NUMBA_CACHE_DIR": str(work / "numba"),
        }
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
        if m is None:  # check that the copy, not an installed smctrack, is what runs
            where = subprocess.run(
                [sys.executable, "-c", "import smctrack; print(smctrack.__file__)"],
                env=env,
                cwd=ROOT,
                capture_output=True,
                text=True,
                check=True,
            ).stdout.strip()
            if not where.startswith(str(work)):
                raise SystemExit(f"error: the copy is not what runs: smctrack from {where}")
        start = time.monotonic()
        proc = subprocess.Popen(
            cmd,
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        live.add(proc)
        try:
            out, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            return Outcome(m, "timeout", time.monotonic() - start, f"> {timeout:.0f} s")
        except BaseException:  # interrupted: take the test run down too
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise
        finally:
            live.discard(proc)
        seconds = time.monotonic() - start
        if m is None:
            status = "baseline-ok" if proc.returncode == 0 else "baseline-failed"
            return Outcome(m, status, seconds, _first_failure(out) if proc.returncode else "")
        if proc.returncode == 0:
            return Outcome(m, "survived", seconds, "")
        return Outcome(m, "killed", seconds, _first_failure(out))
    finally:
        shutil.rmtree(work, ignore_errors=True)


def selection(module: str, extra: list[str] | None, tests_dir: Path | None) -> list[str]:
    """The test files run against a mutant of ``module``: its own first (pytest -x)."""
    if extra:
        return extra
    others = [OWN_TESTS[k] for k in MODULES if k != module]
    files = [OWN_TESTS[module], *COMMON_TESTS, *others]
    return [str(tests_dir / Path(f).name) for f in files] if tests_dir else files


def _interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM cleans up like Ctrl-C: test runs killed, copies removed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--files", nargs="+", choices=MODULES, default=list(MODULES))
    ap.add_argument("--sample", type=int, help="check a random subset of N mutants")
    ap.add_argument("--seed", type=int, default=0, help="seed of --sample (default 0)")
    ap.add_argument("--only", nargs="+", metavar="ID", help="check only these mutant ids")
    ap.add_argument("--list", action="store_true", help="list the mutants, run nothing")
    ap.add_argument("-j", "--jobs", type=int, default=1, help="mutants run at once (default 1)")
    ap.add_argument("--timeout", type=float, help="seconds per mutant (default 3 x baseline)")
    ap.add_argument("--tests", nargs="+", help="test files instead of the default selection")
    ap.add_argument(
        "--tests-dir",
        type=Path,
        help="take the default selection from this copy of tests/ (e.g. an older "
        "one: the kill rate before a change of the tests)",
    )
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, _interrupt)

    every = [m for f in args.files for m in mutants(f)]
    equivalent = [m for m in every if equivalent_reason(m)]
    pool = [m for m in every if not equivalent_reason(m)]
    print(
        f"{len(every)} mutants in {', '.join(args.files)} "
        f"({len(equivalent)} known equivalent, not run)"
    )
    if args.list:
        for m in every:
            tag = "  [equivalent]" if equivalent_reason(m) else ""
            print(f"{m.ident:38s} {m.function:28s} {m.before!r} -> {m.after!r}{tag}")
        return 0
    if args.only:
        known = {m.ident: m for m in every}
        missing = [i for i in args.only if i not in known]
        if missing:
            print(f"error: --only: no such mutant: {', '.join(missing)}", file=sys.stderr)
            return 2
        chosen = [known[i] for i in args.only]
    elif args.sample is not None and args.sample < len(pool):
        chosen = sorted(
            random.Random(args.seed).sample(pool, args.sample),
            key=lambda m: (m.module, m.line, m.col),
        )
    else:
        chosen = pool
    print(f"checking {len(chosen)} mutants")

    with tempfile.TemporaryDirectory(prefix="smctrack-mutation-") as tmp:
        workroot = Path(tmp)
        base = run_one(
            None,
            selection(args.files[0], args.tests, args.tests_dir),
            args.timeout or 3600,
            workroot,
        )
        print(f"baseline: {base.status} in {base.seconds:.1f} s {base.detail}", flush=True)
        if base.status != "baseline-ok":
            return 2
        timeout = args.timeout or max(60.0, 3.0 * base.seconds)

        live: set = set()

        def check(m: Mutant) -> Outcome:
            o = run_one(m, selection(m.module, args.tests, args.tests_dir), timeout, workroot, live)
            print(
                f"{o.status:8s} {o.seconds:5.1f} s  {m.ident:34s} {m.before!r} -> {m.after!r}"
                f"  {o.detail}",
                flush=True,
            )
            return o

        if args.jobs <= 1:
            outcomes = [check(m) for m in chosen]
        else:
            ex = ThreadPoolExecutor(max_workers=args.jobs)
            try:
                outcomes = list(ex.map(check, chosen))
            except BaseException:
                ex.shutdown(wait=False, cancel_futures=True)
                for proc in list(live):
                    os.killpg(proc.pid, signal.SIGKILL)
                raise
            ex.shutdown()

    killed = [o for o in outcomes if o.status in ("killed", "timeout")]
    survived = [o for o in outcomes if o.status == "survived"]
    n = len(outcomes)
    rate = 100.0 * len(killed) / n if n else 100.0
    print(
        f"\nkilled {len(killed)} of {n} ({rate:.1f} %), "
        f"{sum(o.status == 'timeout' for o in outcomes)} by timeout; "
        f"{len(survived)} survived; {len(equivalent)} known equivalent not run"
    )
    lines = {f: (PACKAGE / f).read_text(encoding="utf-8").splitlines() for f in args.files}
    for o in survived:
        m = o.mutant
        print(
            f"  SURVIVED {m.ident}  in {m.function}: {m.before!r} -> {m.after!r}\n"
            f"           {lines[m.module][m.line - 1].strip()}"
        )
    return 0 if not survived else 1


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:
        print("interrupted: test runs ended, copies removed", file=sys.stderr)
        raise SystemExit(130) from None
    except BrokenPipeError:  # e.g. --list | head
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise SystemExit(1) from None
