"""The scenarios shipped with the package: their names, files and descriptions.

Reads the files only (``tomllib``), so that ``smctrack scenarios`` and ``smctrack show`` start
without the simulator; :func:`smctrack.builtin_scenario` loads and validates one.
"""

from __future__ import annotations

import json
import re
import tomllib
from importlib import resources
from pathlib import Path

__all__ = ["BUILTIN_SCENARIOS", "builtin_path", "builtin_scenario_text", "builtin_descriptions"]

#: the built-in scenarios, in the order ``smctrack scenarios`` lists them
BUILTIN_SCENARIOS = ("paper", "realistic", "robot-realistic", "library", "mujoco")


def _scenario_dir():
    return resources.files("smctrack") / "scenarios"


def builtin_path(name: str):
    """The shipped file of a built-in scenario (ValueError for any other name)."""
    path = _scenario_dir() / f"{name}.toml"
    if name not in BUILTIN_SCENARIOS or not path.is_file():
        raise ValueError(
            f"scenario: no built-in scenario '{name}' (known: {', '.join(BUILTIN_SCENARIOS)})"
        )
    return path


def builtin_scenario_text(name: str, portable: bool = False) -> str:
    """The TOML text of a built-in scenario, exactly as shipped (comments included); loading
    it gives :func:`smctrack.builtin_scenario` ``(name)``.  With ``portable`` the data files it
    names relative to itself (the library's CSV path) are named by their absolute path in the
    installed package, so that the text still loads when saved anywhere else (``smctrack
    show``)."""
    path = builtin_path(name)
    text = path.read_text(encoding="utf-8")
    if not portable:
        return text

    def absolute(m: re.Match) -> str:
        data = Path(str(path)).parent / m[2]
        if Path(m[2]).is_absolute() or not data.is_file():
            return m[0]
        return f"{m[1]}{json.dumps(str(data.resolve()))}  # shipped with smctrack"

    return re.sub(r'(?m)^(\s*file\s*=\s*)"([^"\n]+)"', absolute, text)


def builtin_descriptions() -> dict[str, str]:
    """name -> the ``description`` of each built-in scenario, in :data:`BUILTIN_SCENARIOS`
    order (read from the files; the test suite checks each equals the validated scenario's)."""
    return {
        name: tomllib.loads(builtin_path(name).read_text(encoding="utf-8")).get("description", "")
        for name in BUILTIN_SCENARIOS
    }
