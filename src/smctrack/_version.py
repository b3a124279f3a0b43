"""The installed package's version (``smctrack.__version__``), read from its metadata; imports
nothing of smctrack, so that any module may ask for it."""

from __future__ import annotations


def version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("smctrack")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "0.0.0+unknown"
