"""The numba options of smctrack's kernel pieces, written once.

A *piece* is a compiled function that only other compiled functions call (the physics, the laws,
the layouts' packers, the vector math): LLVM inlines it into each kernel (``forceinline``), and
numba builds neither its CPython wrapper nor its C-callable wrapper (``no_cpython_wrapper``,
``no_cfunc_wrapper``), which it would otherwise compile and optimise for each of the ~90 pieces
of a kernel for nothing: a third of a fresh install's first compile (docs/results.md, "First
use").  A piece cannot run from Python (numba would jump to the missing wrapper and crash), so
:func:`piece` gives it a dispatcher class whose Python call raises ``TypeError`` instead; tests
call pieces through :func:`python_callable`.  Kernels, the functions Python calls, use
``numba.njit`` with their own options.

numba compiles a function once per type of its arguments, and a constant argument (``stage=1``)
has its own *literal* type: each constant a caller passes compiles another copy of the piece and
of every piece it calls with it.  That is what the kernels' compile-time constants are for (the
controller kind, the disturbance frame: dead branches are dropped before lowering).  Arguments
that need no such copy are listed as ``runtime`` (``@piece(runtime=("stage",))``): they are typed
by their type alone, so one copy serves every constant; LLVM still folds the constant into each
call site when it inlines the piece.

A piece is never run on its own, so its code is not turned into machine code either: numba
would emit machine code for each piece's module (with every piece it calls linked in) and save it
to the disk cache, ~90 times per kernel.  A piece's code library (:class:`PieceLibrary`) keeps
its optimised LLVM IR for the kernels that link it in and inline it; the disk cache holds that
IR (:class:`PieceCache`).  Emitting machine code also prepares a module's IR for code generation
in place, and the kernels link that prepared IR: for the lane loops of the structure-of-arrays
kernels (``soa.py``, ``envs/_kernel.py``: ``@piece(machine_code=True)``) it made 3.7 % faster
code, so those keep numba's own finalisation (docs/results.md, "First use", session 7).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from llvmlite import binding as ll
from numba import _dynfunc, njit, types  # type: ignore[attr-defined]
from numba.core import compiler
from numba.core.caching import CompileResultCacheImpl, FunctionCache
from numba.core.codegen import JITCodeLibrary
from numba.core.compiler_lock import require_global_compiler_lock
from numba.core.registry import CPUDispatcher

__all__ = [
    "PIECE_OPTIONS",
    "Piece",
    "PieceLibrary",
    "PieceCache",
    "piece",
    "as_piece",
    "keep_kind",
    "python_callable",
]

#: the serialisation kind of a piece's code in the disk cache (LLVM bitcode, no object code)
_BITCODE = "smctrack-piece-bitcode"


class _NoEnvironment:
    """A piece library's view of its codegen: numba stores a function's environment into the
    machine code it loaded (``set_env``); a piece has none, and nothing reads its environment
    (a kernel that inlines it uses its own)."""

    def __init__(self, codegen):
        self._codegen = codegen

    def set_env(self, env_name, env) -> None:
        pass

    def __getattr__(self, name):
        return getattr(self._codegen, name)


class PieceLibrary(JITCodeLibrary):
    """The code library of a kernel piece: finalising it links the pieces it calls into its
    module and optimises it, and stops there (no machine code); kernels link that module in
    (module docstring)."""

    @property
    def codegen(self):
        return _NoEnvironment(self._codegen)

    def finalize(self) -> None:
        require_global_compiler_lock()
        self._raise_if_finalized()
        for library in dict.fromkeys(self._linking_libraries):
            self._reload_init.update(library._reload_init)
            self._final_module.link_in(library._get_module_for_linking(), preserve=True)
        self._optimize_final_module()
        self._final_module.verify()
        self._finalize_dynamic_globals()
        self._verify_declare_only_symbols()
        self._finalized = True

    def serialize_using_object_code(self):
        """What the disk cache keeps of a piece: the module kernels link (no object code)."""
        return (self.name, _BITCODE, self._get_module_for_linking().as_bitcode())

    @classmethod
    def from_bitcode(cls, codegen, name: str, bitcode: bytes) -> PieceLibrary:
        library = cls(codegen, name)
        library._final_module = library._shared_module = ll.parse_bitcode(bitcode)
        library._finalized = True
        return library


def _executable(library: PieceLibrary, fndesc, env):
    """The entry point numba files a compiled piece under (no machine code behind it: a Python
    call goes to :meth:`Piece.__call__` first)."""
    name = fndesc.qualname.split(".")[-1]
    return _dynfunc.make_function(fndesc.lookup_module(), name, "kernel piece", 0, env, (library,))


class _PieceCacheImpl(CompileResultCacheImpl):
    def rebuild(self, target_context, payload):
        """A cached piece: its module for kernels to link, as ``CompileResult._rebuild`` does
        with object code."""
        libdata, fndesc, env, signature, objectmode, lifted, typeann, reload_init, envs = payload
        name, kind, data = libdata
        # numba's own entry ("object": object code and the module to link), e.g. one written
        # before the function was a piece: its module is what a piece keeps
        if kind not in (_BITCODE, "object"):  # pragma: no cover - not written by numba 0.68
            raise ValueError(f"{name}: unknown cache entry kind {kind!r}")
        bitcode = data if kind == _BITCODE else data[1]
        for fn in reload_init or ():
            fn()
        library = PieceLibrary.from_bitcode(target_context.codegen(), name, bitcode)
        fields = {
            "target_context": target_context,
            "typing_context": target_context.typing_context,
            "library": library,
            "environment": env,
            "entry_point": _executable(library, fndesc, env),
            "fndesc": fndesc,
            "type_annotation": typeann,
            "signature": signature,
            "objectmode": objectmode,
            "lifted": lifted,
            "typing_error": None,
            "call_helper": None,
            "metadata": None,
            "reload_init": reload_init,
            "referenced_envs": envs,
        }
        return compiler.CompileResult(**fields)


class PieceCache(FunctionCache):
    """numba's on-disk cache of a function, holding a piece's module (:class:`PieceLibrary`)."""

    _impl_class = _PieceCacheImpl


class _PieceCompiler(compiler.Compiler):
    """numba's nopython pipeline, lowering into a :class:`PieceLibrary`."""

    def compile_extra(self, func):
        codegen = self.state.targetctx.codegen()
        library = PieceLibrary(codegen, func.__qualname__)
        library.enable_object_caching()
        self.state.library = library
        return super().compile_extra(func)


#: numba options of a kernel piece (module docstring); disk-cached (:mod:`smctrack.jitcache`)
PIECE_OPTIONS: dict[str, Any] = {
    "cache": True,
    "error_model": "numpy",
    "forceinline": True,
    "no_cpython_wrapper": True,
    "no_cfunc_wrapper": True,
}


class Piece(CPUDispatcher):
    """The dispatcher of a kernel piece: compiled code calls it as any numba function; a call
    from Python raises ``TypeError`` (it has no CPython wrapper to run)."""

    #: positions of the arguments typed by their type alone (:func:`piece`'s ``runtime``)
    runtime_positions: tuple[int, ...] = ()
    #: compiled by numba's own pipeline, to machine code (:func:`piece`'s ``machine_code``)
    machine_code = False

    def get_call_template(self, args, kws):
        """numba's typing of a call from compiled code: the ``runtime`` arguments' literal
        types (constants) are widened to their types first, so one copy serves them all."""
        if self.runtime_positions:
            _, args = self._compiler.fold_argument_types(args, kws)  # type: ignore[attr-defined]
            kws = {}
            args = tuple(
                types.unliteral(a) if i in self.runtime_positions else a for i, a in enumerate(args)
            )
        return super().get_call_template(args, kws)

    def __call__(self, *args, **kwargs):
        name = self.py_func.__qualname__
        raise TypeError(
            f"{name} is a kernel piece, compiled into the kernels only (no Python entry point): "
            f"call {name}.py_func, or smctrack.engine.jit.python_callable({name})"
        )


def as_piece(
    dispatcher: Any, runtime_positions: tuple[int, ...] = (), machine_code: bool = False
) -> Any:
    """``dispatcher`` (fresh, with :data:`PIECE_OPTIONS`-like options) as a :class:`Piece` whose
    arguments at ``runtime_positions`` are typed by their type alone; compiled into a
    :class:`PieceLibrary` (cached in a :class:`PieceCache`) unless ``machine_code`` (module
    docstring)."""
    if dispatcher.overloads:
        raise ValueError(f"{dispatcher.py_func.__qualname__}: compiled before it became a piece")
    dispatcher.__class__ = Piece
    if runtime_positions:
        dispatcher.runtime_positions = tuple(runtime_positions)
    if machine_code:
        dispatcher.machine_code = True
    else:
        dispatcher._compiler.pipeline_class = _PieceCompiler
        if isinstance(dispatcher._cache, FunctionCache):
            dispatcher._cache = PieceCache(dispatcher.py_func)
    return dispatcher


def piece(
    func: Callable | None = None, *, runtime: tuple[str, ...] = (), machine_code: bool = False
) -> Any:
    """Decorator: compile ``func`` as a kernel piece with :data:`PIECE_OPTIONS`: ``@piece``, or
    ``@piece(runtime=("stage", ...), machine_code=True)`` (the arguments that constants must not
    specialise; numba's own finalisation: module docstring)."""

    def make(f: Callable) -> Any:
        names = f.__code__.co_varnames[: f.__code__.co_argcount]
        unknown = set(runtime) - set(names)
        if unknown:
            raise TypeError(f"{f.__qualname__}: runtime names no argument: {sorted(unknown)}")
        positions = tuple(names.index(n) for n in runtime)
        return as_piece(njit(**PIECE_OPTIONS)(f), positions, machine_code)

    return make if func is None else make(func)


def keep_kind(original: Any, copy: Any) -> Any:
    """``copy`` (a fresh recompiled copy of ``original``, engine/relink.py and
    engine/fastmath.py) as a :class:`Piece` like ``original`` where that is one."""
    if not isinstance(original, Piece):
        return copy
    return as_piece(copy, original.runtime_positions, original.machine_code)


@functools.cache
def python_callable(fn: CPUDispatcher) -> Callable[..., Any]:
    """A compiled function that Python can call, running the piece ``fn`` (for tests and
    notebooks; compiled at its first call, not cached on disk)."""

    @njit(error_model="numpy")
    def call(*args):
        return fn(*args)

    return call
