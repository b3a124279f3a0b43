"""Start-up: ``import smctrack`` is lazy, the light commands never load the simulator, every
kernel module registers the kernel cache whichever is imported first, and the command's signal
handler covers its whole life (start-up and the end included)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import smctrack as st
from smctrack.kernel.jitcache import PACKAGE_DIR

SRC = str(Path(__file__).resolve().parents[1] / "src")
HEAVY = ("numba", "numpy", "pydantic", "scipy", "matplotlib")


def _env():
    return {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=_env(), capture_output=True, text=True
    )


def _loaded_after(argv: list[str]) -> tuple[int, list[str], str]:
    """(exit status, heavy modules loaded, stderr) of the command ``argv`` run through its
    entry point in a fresh process."""
    proc = _python(f"""
        import atexit, json, sys
        heavy = {HEAVY!r}
        atexit.register(lambda: print(json.dumps([m for m in heavy if m in sys.modules])))
        from smctrack.__main__ import main
        sys.argv = ["smctrack", *{argv!r}]
        main()
        """)
    return proc.returncode, json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_import_smctrack_loads_neither_numba_nor_numpy():
    proc = _python(f"""
        import sys, smctrack
        print([m for m in {HEAVY!r} if m in sys.modules])
        """)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize(
    "argv,code",
    [
        (["--version"], 0),
        (["--help"], 0),
        (["simulate", "--help"], 0),
        (["scenarios"], 0),
        (["show", "paper"], 0),
        (["show", "nope"], 2),  # an error for a bad argument
        (["simulate"], 2),  # click's: missing argument
        (["sweep", "paper", "--runs", "0", "--out", "x"], 2),
        (["frobnicate"], 2),
    ],
)
def test_the_light_commands_and_bad_arguments_start_without_the_simulator(argv, code):
    status, heavy, err = _loaded_after(argv)
    assert status == code, err
    assert heavy == [], (argv, heavy)


def test_scenarios_lists_the_validated_descriptions():
    """``scenarios`` reads the files without validating them: the same text as the scenarios'."""
    from smctrack.studies.builtins import BUILTIN_SCENARIOS, builtin_descriptions

    assert builtin_descriptions() == {
        n: st.builtin_scenario(n).description for n in BUILTIN_SCENARIOS
    }


def test_the_public_names_are_the_eager_ones():
    """Every name of ``__all__`` resolves (``from smctrack import *``), to the object its
    module defines; ``smctrack.simulate`` stays the function after ``import
    smctrack.simulate`` binds the submodule; unknown names raise AttributeError."""
    proc = _python("""
        import types
        import smctrack as st
        import smctrack.engine.simulate_mujoco  # imports the submodule smctrack.engine.simulate
        import smctrack.engine.simulate
        from smctrack import *  # noqa
        from smctrack.engine.simulate import simulate as f
        assert st.simulate is f and isinstance(st.simulate, types.FunctionType), st.simulate
        assert set(st.__all__) <= set(dir(st))
        for name in st.__all__:
            assert getattr(st, name) is not None, name
        assert isinstance(st.kernel, types.ModuleType)  # a submodule by attribute
        assert isinstance(st.__version__, str)
        try:
            st.no_such_name
        except AttributeError as e:
            assert "no_such_name" in str(e)
        else:
            raise AssertionError("no AttributeError")
        print("ok")
        """)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def _kernel_modules() -> list[str]:
    """The package's modules that import numba (define or call kernels)."""
    out = []
    for p in sorted(PACKAGE_DIR.rglob("*.py")):
        text = p.read_text(encoding="utf-8")
        if ("\nimport numba" in text or "\nfrom numba" in text) and p.name != "jitcache.py":
            mod = ".".join(p.relative_to(PACKAGE_DIR).with_suffix("").parts)
            out.append("smctrack." + mod.removesuffix(".__init__"))
    return out


def test_every_kernel_module_registers_the_kernel_cache_when_imported_first():
    """numba picks a function's cache locator when the function is defined: whichever kernel
    module a program imports first, each cached dispatcher of the package files its kernels
    in smctrack's cache (:mod:`smctrack.kernel.jitcache`), not beside the sources."""
    modules = _kernel_modules()
    assert len(modules) >= 10 and "smctrack.model.robot" in modules
    script = """
        import importlib, sys
        importlib.import_module(sys.argv[1])
        from smctrack.kernel.jitcache import KernelCacheLocator
        from numba.core.registry import CPUDispatcher
        bad, n = [], 0
        for name, mod in list(sys.modules.items()):
            if not name.startswith("smctrack"):
                continue
            for attr, obj in vars(mod).items():
                cache = getattr(obj, "_cache", None) if isinstance(obj, CPUDispatcher) else None
                if cache is not None and hasattr(cache, "_impl"):
                    n += 1
                    if not isinstance(cache._impl.locator, KernelCacheLocator):
                        bad.append(f"{name}.{attr}")
        print(n, bad)
        """
    total = 0
    for module in modules:
        if module.startswith("smctrack.envs") or module == "smctrack.engine.simulate_mujoco":
            continue  # (optional extras; they import the engine and the model first)
        proc = subprocess.run(
            [sys.executable, "-c", textwrap.dedent(script), module],
            env=_env(),
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0, (module, proc.stderr)
        n, bad = proc.stdout.split(" ", 1)
        assert bad.strip() == "[]", (module, proc.stdout)
        total += int(n)
    assert total > 50  # (cached dispatchers seen, summed over the imports)


# -- the command's signal handler, from the first statement to the last ----------------------


def _entry(before: str, argv: list[str], after: str = "") -> subprocess.CompletedProcess:
    """The command's entry point in a fresh process, with the code ``before`` run first inside
    it (before the command line is imported) and ``after`` once the command has returned."""
    return _python(f"""
        import os, signal, sys
        from smctrack import signals as _signals

        def command():
            {before}
            from smctrack.cli import main
            try:
                main({argv!r}, prog_name="smctrack")
            finally:
                {after or "pass"}

        _signals.run(command)
        """)


@pytest.mark.parametrize(
    "sig,code,word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_a_signal_while_the_command_starts_ends_it_with_the_line(tmp_path, sig, code, word):
    """A signal while the command's modules import (the handler only remembers it there; a
    KeyboardInterrupt inside an import would leave the module half-made): the command does not
    start, one line, no traceback."""
    out = tmp_path / "o"
    proc = _entry(f"os.kill(os.getpid(), {int(sig)})", ["simulate", "paper", "--out", str(out)])
    assert proc.returncode == code, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"{word}: nothing was written to the output folder; rerun the command"
    ]
    assert not out.exists()


@pytest.mark.parametrize(
    "sig,code,word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_a_signal_after_the_command_wrote_its_outputs_says_they_are_complete(
    paper, tmp_path, sig, code, word
):
    from smctrack import dump_scenario

    f = tmp_path / "short.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.2, name="short")))
    out = tmp_path / "o"
    argv = ["simulate", str(f), "--out", str(out), "--no-figures"]
    proc = _entry("pass", argv, after=f"os.kill(os.getpid(), {int(sig)})")
    assert proc.returncode == code, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[-1] == f"{word}: after the job had finished: {out} is complete", lines
    assert "Traceback" not in proc.stderr
    assert json.loads((out / ".smctrack.json").read_text())["complete"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_the_shutdown_neither_kills_nor_changes_the_status(sig):
    """Once the exit status is decided the signals are ignored, process-wide, through Python's
    finalisation (which puts back the default action of a handled signal: a Ctrl-C there
    killed the process with no line). Sent from an atexit function (the shutdown), the signal
    leaves the status as decided."""
    proc = _python(f"""
        import atexit, os, signal, sys
        from smctrack import signals as _signals

        def late():
            print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN,
                  signal.getsignal(signal.SIGTERM) is signal.SIG_IGN, flush=True)
            os.kill(os.getpid(), {int(sig)})

        def command():
            atexit.register(late)
            sys.exit(0)

        _signals.run(command)
        """)
    assert proc.returncode == 0, (proc.returncode, proc.stderr)
    assert proc.stdout.split() == ["True", "True"] and proc.stderr == ""


def test_a_signal_ignored_at_start_stays_ignored_by_the_entry_point():
    """``cmd &`` in a script starts the command with SIGINT ignored: the entry point keeps it
    so (the job runs to its end), and handles SIGTERM."""
    proc = _python("""
        import signal
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        from smctrack import signals as _signals
        latch = _signals.SignalLatch().install()
        print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN,
              signal.getsignal(signal.SIGTERM) == latch.handler)
        """)
    assert proc.stdout.split() == ["True", "True"], proc.stderr
