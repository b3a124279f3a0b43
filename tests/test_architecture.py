"""The package's import structure: the layers of tests/layers.toml (no import of a higher layer,
no cycle), a CLI that only parses and calls, and the public names kept where they were.

The import graph is read with ``ast`` from the sources (imports inside functions included: a
function-local import hides a cycle from Python, not from a reader)."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

import smctrack

ROOT = Path(smctrack.__file__).parent
LAYERS_FILE = Path(__file__).with_name("layers.toml")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in ROOT.rglob("*.py")}
PACKAGES = {m for m, p in MODULES.items() if p.name == "__init__.py"}


def _imports(tree: ast.Module, local: bool):
    """The import statements of a module: top level only, or (``local``) anywhere, less those
    under ``if TYPE_CHECKING:``."""
    if not local:
        yield from (n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom))
        return
    skip = {
        id(c)
        for n in ast.walk(tree)
        if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test)
        for c in ast.walk(n)
    }
    yield from (
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Import | ast.ImportFrom) and id(n) not in skip
    )


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> list[tuple[str, str]]:
    """(smctrack module, imported name) pairs of one import statement."""
    if isinstance(node, ast.Import):
        return [(a.name, "") for a in node.names if a.name in MODULES]
    if node.level:
        base = module.split(".") if module in PACKAGES else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        source = ".".join([*base, *([node.module] if node.module else [])])
    else:
        source = node.module or ""
    out = []
    for a in node.names:
        sub = f"{source}.{a.name}"
        if sub in MODULES:  # from package import module
            out.append((sub, ""))
        elif source in MODULES:
            out.append((source, a.name))
    return out


def import_graph(local: bool, packages: bool = False) -> dict[str, set[str]]:
    """module -> the smctrack modules it imports; ``packages``: with the package ``__init__``
    files (as importers and as imported modules), else without them (they only collect
    names)."""
    graph = {}
    for m, path in MODULES.items():
        if m in PACKAGES and not packages:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        graph[m] = {
            t
            for n in _imports(tree, local)
            for t, _ in _targets(m, n)
            if packages or t not in PACKAGES
        } - {m}
    return graph


def read_layers(path: Path = LAYERS_FILE) -> tuple[dict[str, int], dict[tuple[str, str], str]]:
    """(layer entry -> its height, door (importer, imported) -> reason) of a layers file."""
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    height = {layer: i for i, layer in enumerate(doc["order"])}
    assert set(height) == set(doc["layers"]), "order and [layers] name the same layers"
    entries = {e: height[layer] for layer, es in doc["layers"].items() for e in es}
    doors = {}
    for edge, reason in doc.get("doors", {}).items():
        a, b = (s.strip() for s in edge.split("->"))
        doors[(a, b)] = reason
    return entries, doors


def layer_of(module: str, entries: dict[str, int]) -> int | None:
    """The height of ``module``'s layer: its longest entry (``smctrack`` alone: the package's
    ``__init__``), or None."""
    best = None
    for e in entries:
        if module == e or (e != "smctrack" and module.startswith(e + ".")):
            if best is None or len(e) > len(best):
                best = e
    return None if best is None else entries[best]


def layer_breaks(graph, entries, doors) -> list[str]:
    """Every import of a higher layer that is not a door, as ``a -> b``."""
    return sorted(
        f"{a} -> {b}"
        for a, deps in graph.items()
        for b in deps
        if layer_of(b, entries) > layer_of(a, entries) and (a, b) not in doors
    )


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_reader_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
    assert cycles({"a": {"b"}, "b": set()}) == []
    graph = import_graph(local=True)
    assert "smctrack.studies.reproduce" in graph["smctrack.cli"]  # a function-local import
    assert "smctrack.engine.simulate" in graph["smctrack.studies.scenario"]


def test_no_import_cycle_between_modules_at_import_time():
    assert cycles(import_graph(local=False)) == []


def test_every_module_is_in_a_layer():
    entries, _ = read_layers()
    assert [m for m in sorted(MODULES) if layer_of(m, entries) is None] == []
    assert all(m in MODULES for m in entries), "every entry of layers.toml is a module"


def test_no_module_imports_a_higher_layer():
    """Through imports inside functions and ``__init__`` files too: the only imports of a
    higher layer are the doors of layers.toml."""
    entries, doors = read_layers()
    graph = import_graph(local=True, packages=True)
    assert layer_breaks(graph, entries, doors) == []
    for a, b in doors:
        assert b in graph[a], f"the door {a} -> {b} is not used: remove it from layers.toml"
        top = import_graph(local=False, packages=True)[a]
        assert b not in top, f"the door {a} -> {b} must be an import inside a function"


def test_no_import_cycle_at_all():
    """No cycle through imports inside functions and ``__init__`` files either (the doors
    aside: a method of the result object may hand over to output/)."""
    _, doors = read_layers()
    graph = import_graph(local=True, packages=True)
    graph = {a: {b for b in deps if (a, b) not in doors} for a, deps in graph.items()}
    assert [sorted(c) for c in cycles(graph)] == []


def test_the_layer_check_catches_an_output_to_studies_import(tmp_path):
    """The check fails on an import of a higher layer added on purpose (output -> studies)."""
    entries, doors = read_layers()
    graph = import_graph(local=True, packages=True)
    graph["smctrack.output.plots"] = graph["smctrack.output.plots"] | {"smctrack.studies.sweep"}
    assert layer_breaks(graph, entries, doors) == [
        "smctrack.output.plots -> smctrack.studies.sweep"
    ]
    assert layer_breaks({"smctrack.kernel.jit": {"smctrack.model.robot"}}, entries, {}) != []
    assert layer_breaks({"smctrack.engine.batch": {"smctrack.kernel.jit"}}, entries, {}) == []


@pytest.mark.parametrize(
    "a, b",
    [
        ("smctrack.output.report", "smctrack.studies.reproduce"),
        ("smctrack.studies.scenario", "smctrack.studies.sweep"),
    ],
)
def test_report_and_reproduce_scenario_and_sweep_are_not_in_one_cycle(a, b):
    """Not even through imports inside functions: Table I lives in studies/paper.py, the sweep
    schema in studies/distributions.py."""
    shared = [c for c in cycles(import_graph(local=True)) if {a, b} <= c]
    assert not shared, f"{a} and {b} import each other (through {sorted(shared[0])})"


@pytest.mark.parametrize(
    "module",
    [
        "smctrack.studies.paper",
        "smctrack.studies.distributions",
        "smctrack.studies.errors",
    ],
)
def test_leaf_modules_import_no_study_machinery(module):
    """The paper's data imports nothing of smctrack; the sweep schema and the error walker
    nothing from the studies (so that the schema, the sweep and the CLI can all import them)."""
    deps = import_graph(local=True)[module]
    if module.endswith("paper"):
        assert deps == set()
    else:
        assert not {d for d in deps if d.startswith("smctrack.studies.")}, deps


def test_cli_imports_no_private_name():
    """cli.py parses and calls: it imports public names only (no ``from .x import _y``, no
    ``module._y``)."""
    tree = ast.parse((ROOT / "cli.py").read_text(encoding="utf-8"))
    modules = set()  # local names bound to smctrack modules
    private = []
    for n in ast.walk(tree):
        if isinstance(n, ast.ImportFrom):
            for t, name in _targets("smctrack.cli", n):
                alias = next(a for a in n.names if a.name in (name, t.rsplit(".", 1)[-1]))
                if name.startswith("_") and name != "__version__":
                    private.append(f"from {t} import {name}")
                if not name:
                    modules.add(alias.asname or alias.name)
                if t.rsplit(".", 1)[-1].startswith("_"):
                    private.append(f"module {t}")
    for n in ast.walk(tree):
        if (
            isinstance(n, ast.Attribute)
            and isinstance(n.value, ast.Name)
            and n.value.id in modules
            and n.attr.startswith("_")
        ):
            private.append(f"{n.value.id}.{n.attr}")
    assert private == []


def test_public_names_stay_where_they_were():
    """``import smctrack as st`` keeps every public name, and the names that moved into the new
    modules are still importable from the old ones (the same objects)."""
    from smctrack.studies import distributions, errors, paper, reproduce, scenario, sweep

    assert all(hasattr(smctrack, n) for n in smctrack.__all__)
    for module in (distributions, errors, paper, reproduce, scenario, sweep):
        assert all(hasattr(module, n) for n in module.__all__), module.__name__
    assert sweep.SweepSpec is distributions.SweepSpec is scenario.SweepSpec
    assert sweep.Distribution is distributions.Distribution
    assert sweep.draw_values is distributions.draw_values
    assert reproduce.PAPER_TABLE_I is paper.PAPER_TABLE_I
    assert reproduce.REPRODUCE_CONTROLLERS == paper.PAPER_CONTROLLERS == ("ntsm", "nftsm", "tntsm")
    assert scenario.ScenarioError is errors.ScenarioError is smctrack.ScenarioError
    assert scenario.validation_error_lines is not None


def test_tune_and_sweep_keep_the_names_of_their_split_modules():
    """tune.py and sweep.py are split by concern (objective, sampling, storage, write-through,
    signals; plan, Dask cluster; their files in output/); the names are still importable from
    them, the same objects."""
    pytest.importorskip("optuna")
    from smctrack.output import sweep_files, tune_files
    from smctrack.studies import (
        sweep,
        sweep_cluster,
        sweep_plan,
        tune,
        tune_objective,
        tune_sampling,
        tune_signals,
        tune_storage,
        tune_writethrough,
    )

    assert all(hasattr(tune, n) for n in tune.__all__)
    for new, names in (
        (tune_objective, ["Objective", "Score", "TrialFailed", "NoScoredTrial", "risk"]),
        (tune_sampling, ["suggest", "stream_seed", "GAIN_DIGITS", "OPTUNA_MISSING"]),
        (tune_storage, ["study_identity", "check_db_files", "RESUME_IGNORES", "_mismatch"]),
        (tune_writethrough, ["WriteThrough", "WRITE_THROUGH_OPTUNA", "write_through_supported"]),
        (tune_signals, ["_deferred_signals"]),
        (tune_files, ["tune_html", "finished_trials"]),
    ):
        assert all(getattr(tune, n) is getattr(new, n) for n in names), new.__name__
    for new, names in (
        (sweep_plan, ["SweepPlan", "run_scenario_of", "RESUME_IGNORES"]),
        (sweep_cluster, ["connect_scheduler", "close_client", "ClusterLost", "SchedulerError"]),
        (sweep_files, ["SweepColumns", "read_columns", "read_rows", "summary_markdown"]),
        (sweep_files, ["SweepIntegrityError", "summarize", "worst_runs", "STATUSES"]),
    ):
        assert all(getattr(sweep, n) is getattr(new, n) for n in names), new.__name__


@pytest.mark.parametrize("module", ["smctrack.output.tune_files", "smctrack.output.sweep_files"])
def test_the_files_of_tune_and_sweep_are_written_without_study_code(module):
    """The writers of tune's and sweep's results (output/) get what they write as data: they
    import nothing of smctrack.studies, not even inside a function."""
    deps = import_graph(local=True)[module]
    assert not {d for d in deps if d.startswith("smctrack.studies")}, deps


def _positional(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    return len(fn.args.posonlyargs) + len(fn.args.args)


@pytest.mark.parametrize(
    "module", ["studies.tune", "studies.sweep", "output.tune_files", "output.sweep_files"]
)
def test_tune_and_sweep_take_at_most_ten_positional_parameters(module):
    """The runner takes one options object (TuneOptions) or keyword-only arguments: no function
    of tune's and sweep's modules, nor smctrack.tune and ``smctrack tune``, takes more than ten
    positional parameters."""
    paths = [p for m, p in MODULES.items() if m.startswith(f"smctrack.{module}")]
    funcs = [
        (p.name, n.name, _positional(n))
        for p in paths
        for n in ast.walk(ast.parse(p.read_text(encoding="utf-8")))
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
    ]
    for name, path in (("tune", "api.py"), ("tune", "cli.py")):
        tree = ast.parse((ROOT / path).read_text(encoding="utf-8"))
        fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == name)
        funcs.append((path, name, _positional(fn)))
    assert funcs and [f for f in funcs if f[2] > 10] == []
