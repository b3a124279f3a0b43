"""Validation errors as one line per problem: ``FILE: field.path: message (allowed values)``.

The walker follows a pydantic error location through the schema (dropping the tags pydantic
inserts for tagged unions), writes the path as a user writes it in TOML and states what the field
accepts, read from its annotation and constraints.  It knows no schema of its own: the scenario
schema (:mod:`.scenario`) passes its root model.
"""

from __future__ import annotations

import datetime
import difflib
import re
import types
import typing
from typing import TYPE_CHECKING, Any

import annotated_types as at
from pydantic import BaseModel, ValidationError

from ..control.smc import CONTROLLERS, _SMCParams

if TYPE_CHECKING:
    from pydantic_core import ErrorDetails

__all__ = [
    "ScenarioError",
    "FieldProblems",
    "error_lines",
    "oneline",
    "field_path",
    "path_segment",
]


class FieldProblems(ValueError):
    """Several cross-field problems at once, each ``(field path, message)`` (a model validator
    raises it; :func:`error_lines` gives one line per problem)."""

    def __init__(self, items: list[tuple[str, str]]):
        super().__init__("; ".join(f"{p}: {m}" for p, m in items))
        self.items = items


class ScenarioError(ValueError):
    """Invalid scenario (a ``ValueError``): ``lines`` holds one message per problem, each
    ``FILE: field.path: message`` naming the allowed values and what the file holds.

    Examples:
        >>> import smctrack as st
        >>> try:
        ...     st.builtin_scenario("paper").with_changes(final_time=-1.0)
        ... except st.ScenarioError as exc:
        ...     print(exc.lines[0])                       # doctest: +ELLIPSIS
        paper (changed): final_time: must be a finite number ..., got -1.0
    """

    def __init__(self, lines: list[str]):
        super().__init__("\n".join(lines))
        self.lines = lines


def _models_in(ann) -> list:
    args: tuple[Any, ...] = getattr(ann, "__args__", ())
    meta = getattr(ann, "__metadata__", ())
    if meta:  # Annotated[X, ...]
        return _models_in(args[0])
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return [ann]
    return [m for a in args for m in _models_in(a)]


def _is_model(x) -> bool:
    return isinstance(x, type) and issubclass(x, BaseModel)


def oneline(text: str, limit: int = 400) -> str:
    """Escape every non-printable character (newlines, line separators, controls); clip."""
    text = "".join(
        c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text
    )
    return text if len(text) <= limit else text[: limit - 3] + "..."


def path_segment(part) -> str:
    if isinstance(part, int):
        return f"[{part}]"
    s = str(part)
    if re.fullmatch(r"[A-Za-z0-9_-]+", s):
        return s
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def field_path(parts: list) -> str:
    out = ""
    for p in parts:
        seg = path_segment(p)
        out += seg if (seg.startswith("[") or not out) else "." + seg
    return out


def _optional_of(ann):
    """X of ``X | None`` (``ann`` itself otherwise)."""
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(ann) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return ann


def _walk(
    schema: type[BaseModel], loc: tuple, key_last: bool = False
) -> tuple[list, type | None, Any]:
    """Follow a pydantic error location through the model ``schema``.

    Returns (the location as a user writes it, the model in which the last key was looked up,
    the FieldInfo or annotation of the last key), dropping the discriminator tags pydantic
    inserts for tagged unions.  With ``key_last`` the last element is the user's key (an unknown
    key), never a tag, even when it is spelt like the table's kind.
    """
    node: Any = schema
    shown: list = []
    parent, target = None, None
    i = 0
    while i < len(loc):
        part = loc[i]
        node = _optional_of(node)  # X | None: the location continues inside X
        if _is_model(node):
            kind = node.model_fields.get("kind")
            if (
                part not in node.model_fields
                and kind is not None
                and kind.default == part
                and not (key_last and i == len(loc) - 1)
            ):
                i += 1  # the tag pydantic inserts for a one-member tagged union
                continue
            parent, target = node, node.model_fields.get(part)
            shown.append(part)
            node = target.annotation if target is not None else None
            i += 1
            continue
        origin = typing.get_origin(node)
        if origin is dict:  # dict[str, X]: the user's key
            shown.append(part)
            node = target = typing.get_args(node)[1]
            parent = None
            i += 1
            continue
        if origin is tuple and isinstance(part, int):
            shown.append(part)
            node = target = typing.get_args(node)[0]
            i += 1
            continue
        cands = _models_in(node) if node is not None else []
        tagged = [
            c for c in cands if "kind" in c.model_fields and c.model_fields["kind"].default == part
        ]
        if tagged:  # the discriminator tag pydantic inserts for tagged unions
            node = tagged[0]
            i += 1
        elif len(cands) == 1:
            node = cands[0]
        else:  # outside the schema: show the rest as it is
            shown += list(loc[i:])
            return shown, None, None
    return shown, parent, target


_TOML_TYPES = (
    (bool, "boolean"),
    (int, "integer"),
    (float, "float"),
    (str, "string"),
    (dict, "table"),
    (list, "array"),
    (tuple, "array"),
    (datetime.datetime, "date-time"),
    (datetime.date, "date"),
    (datetime.time, "time"),
)


def _type_name(v) -> str:
    return next((name for t, name in _TOML_TYPES if isinstance(v, t)), type(v).__name__)


def _value(v, with_type: bool = False) -> str:
    """A short rendering of a user's value, in TOML terms."""
    if isinstance(v, bool):
        text = "true" if v else "false"
    elif isinstance(v, int):
        digits = str(abs(v))
        if len(digits) > 20:
            digits = f"{digits[:6]}...({len(digits)} digits)"
        text = ("-" if v < 0 else "") + digits
    elif isinstance(v, float):
        text = repr(v)
    elif isinstance(v, str):
        text = '"' + (v if len(v) <= 40 else v[:37] + "...") + '"'
    elif isinstance(v, dict):
        return "a table"
    elif isinstance(v, list | tuple):
        return "an array"
    elif isinstance(v, datetime.date | datetime.time):
        text = v.isoformat()
    else:
        text = type(v).__name__
    return f"{text} ({_type_name(v)})" if with_type else text


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


#: extra conditions stated in the allowed values of some fields
_NOTES = {"p": "odd, with 1 < p/q < 2", "q": "odd, with 1 < p/q < 2", "gamma": "> p/q"}


_SINGULAR = {
    "strings": "string",
    "numbers": "number",
    "integers": "integer",
    "tables": "table",
    "arrays": "array",
    "values": "value",
}


def _count(meta) -> str:
    """'at least 1' / '2 or 3' / 'at most 4' from a field's length limits, or ''."""
    lo = next((m.min_length for m in meta if isinstance(m, at.MinLen)), None)
    hi = next((m.max_length for m in meta if isinstance(m, at.MaxLen)), None)
    if hi is None:
        return "" if lo is None else f"at least {lo}"
    if lo is None:
        return f"at most {hi}"
    if lo == hi:
        return str(lo)
    return f"{lo} or {hi}" if hi == lo + 1 else f"{lo} to {hi}"


def _allowed(parent, target, schema: type[BaseModel] | None = None) -> str:
    """What a field accepts, e.g. 'a finite number in (0, 1]' or "one of 'sign', 'sat'"."""
    if target is None:
        return ""
    ann = getattr(target, "annotation", target)
    meta = list(getattr(target, "metadata", ()))
    args = [a for a in typing.get_args(ann) if a is not type(None)]
    if typing.get_origin(ann) in (typing.Union, types.UnionType) and len(args) == 1:
        ann = args[0]  # X | None
    origin = typing.get_origin(ann)
    nonempty = any(isinstance(m, at.MinLen) for m in meta)
    if origin is typing.Literal:
        return "one of " + ", ".join(f"'{v}'" for v in typing.get_args(ann))
    if ann is str:
        return "a non-empty string" if nonempty else "a string"
    if origin is dict:
        if parent is schema is not None and target is schema.model_fields.get("controllers"):
            return "a table of at least one controller table ([controllers.NAME])"
        n = _count(meta)
        noun = "entry" if n.split(" ")[-1] == "1" else "entries"
        if n in ("1", "at least 1", "at most 1"):
            n = n.replace("1", "one")
        return f"a table of {n} {noun}" if n else "a table"
    if origin in (tuple, list):
        items = typing.get_args(ann)
        item = items[0] if items else None
        if getattr(item, "__metadata__", ()):  # Annotated[float, ...]
            item = typing.get_args(item)[0]
        names: dict[Any, str] = {str: "strings", float: "numbers", int: "integers"}
        what = "tables" if _models_in(item) else names.get(item, "values")
        if typing.get_origin(item) in (tuple, list):
            what = "arrays"
        fixed = origin is tuple and items and Ellipsis not in items
        n = str(len(items)) if fixed else _count(meta)
        if n in ("1", "at least 1", "at most 1"):  # "at least one string", not "1 strings"
            n, what = n.replace("1", "one"), _SINGULAR[what]
        return f"an array of {n} {what}" if n else f"an array of {what}"
    if _models_in(ann):
        return "a table"
    if ann not in (int, float):
        return ""
    lo = next(((m.gt, "(") for m in meta if isinstance(m, at.Gt)), None) or next(
        ((m.ge, "[") for m in meta if isinstance(m, at.Ge)), None
    )
    hi = next(((m.lt, ")") for m in meta if isinstance(m, at.Lt)), None) or next(
        ((m.le, "]") for m in meta if isinstance(m, at.Le)), None
    )
    text = "an integer" if ann is int else "a finite number"
    if lo and hi:
        text += f" in {lo[1]}{_num(lo[0])}, {_num(hi[0])}{hi[1]}"
    elif lo:
        text += f" {'>' if lo[1] == '(' else '>='} {_num(lo[0])}"
    elif hi:
        text += f" {'<' if hi[1] == ')' else '<='} {_num(hi[0])}"
    note = None
    if parent is not None and issubclass(parent, _SMCParams):
        name = next((k for k, f in parent.model_fields.items() if f is target), None)
        note = _NOTES.get(name) if name is not None else None
    if not note:
        return text
    return f"{text} {note}" if note.startswith(">") else f"{text}, {note}"


def _unknown_key(key: str, parent) -> str:
    known = list(parent.model_fields) if parent is not None else []
    if parent is not None and issubclass(parent, _SMCParams):
        owners = [n for n, spec in CONTROLLERS.items() if key in spec.params.model_fields]
        if owners:
            return (
                f"unknown key for kind '{parent.model_fields['kind'].default}'; "
                f"'{key}' is a parameter of {', '.join(owners)}"
            )
    tag = getattr(parent.model_fields.get("kind"), "default", None) if parent else None
    if tag is not None and key == tag:  # e.g. ntsm = 1 in a table of kind "ntsm"
        return (
            f"unknown key; '{key}' is this table's kind (kind = \"{key}\"), not a key "
            f"(allowed keys: {', '.join(known)})"
        )
    close = difflib.get_close_matches(key, known, n=1)
    if close:
        return f"unknown key; did you mean '{close[0]}'?"
    return f"unknown key (allowed keys: {', '.join(known)})" if known else "unknown key"


def _did_you_mean(value, options) -> str:
    if not isinstance(value, str):
        return ""
    close = difflib.get_close_matches(value, [str(o) for o in options], n=1)
    return f"; did you mean '{close[0]}'?" if close else ""


_PREFIX = re.compile(r"([A-Za-z_]\w*(?:\[\d+\])?(?:\.[A-Za-z_]\w*(?:\[\d+\])?)*): (.+)")
_TYPE_ERRORS = {
    "float_type",
    "float_parsing",
    "int_type",
    "int_parsing",
    "int_from_float",
    "string_type",
    "bool_type",
    "bool_parsing",
    "model_type",
    "model_attributes_type",
    "dict_type",
    "tuple_type",
    "list_type",
    "int_parsing_size",
}


def _error_lines(err: ErrorDetails, schema: type[BaseModel]) -> list[tuple[str, str]]:
    """(path, message) pairs for one pydantic error of a ``schema`` instance."""
    loc, kind, value = tuple(err["loc"]), err["type"], err.get("input")
    ctx = err.get("ctx") or {}
    if loc and loc[-1] == "[key]":  # a table key (a controller label, a trajectory name)
        loc = loc[:-1]
    keyed = kind == "extra_forbidden"
    shown, parent, target = _walk(schema, loc, key_last=keyed) if loc else ([], None, None)
    path = field_path(shown)
    allowed = _allowed(parent, target, schema)
    if kind == "value_error":
        exc = ctx.get("error")
        items = (
            exc.items
            if isinstance(exc, FieldProblems)
            else [("", err["msg"].removeprefix("Value error, "))]
        )
        out = []
        for sub, msg in items:
            m = _PREFIX.fullmatch(msg) if not sub else None
            if m:
                sub, msg = m.group(1), m.group(2)
            full = ".".join(x for x in (path, sub) if x).replace(".[", "[")
            out.append((full or "(top level)", msg))
        return out
    if kind == "extra_forbidden":
        return [(path, _unknown_key(str(loc[-1]), parent))]
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        cands = _models_in(getattr(target, "annotation", target))
        tags = [c.model_fields["kind"].default for c in cands]
        expected = ", ".join(f"'{t}'" for t in tags)
        kpath = field_path([*shown, "kind"])
        if kind == "union_tag_not_found":
            hint = (
                " (or name the table after one)"
                if parent is None and shown and shown[0] == "controllers"
                else ""
            )
            return [(kpath, f"missing; must be one of {expected}{hint}")]
        tag = ctx.get("tag")
        return [(kpath, f'must be one of {expected}, got "{tag}"{_did_you_mean(tag, tags)}')]
    if kind == "missing" and loc and isinstance(loc[-1], int):  # an item of a fixed-size array
        shown, parent, target = _walk(schema, loc[:-1])
        allowed = _allowed(parent, target, schema)
        got = f", got {len(value)}" if isinstance(value, list | tuple) else ""
        return [(field_path(shown), f"must be {allowed or 'a longer array'}{got}")]
    if kind == "missing":
        return [(path, f"missing; must be {allowed}" if allowed else "missing")]
    if kind == "literal_error":
        options = typing.get_args(getattr(target, "annotation", target))
        return [
            (
                path,
                f"must be {allowed}, got {_value(value, not isinstance(value, str))}"
                f"{_did_you_mean(value, options)}",
            )
        ]
    if kind in _TYPE_ERRORS:
        return [(path, f"must be {allowed or 'of another type'}, got {_value(value, True)}")]
    if kind in (
        "finite_number",
        "greater_than",
        "greater_than_equal",
        "less_than",
        "less_than_equal",
    ):
        return [(path, f"must be {allowed}, got {_value(value)}")]
    if kind in ("too_short", "too_long", "string_too_short"):
        return [(path, f"must be {allowed}" if allowed else err["msg"])]
    if kind == "string_too_long" and isinstance(value, str):
        most = err.get("ctx", {}).get("max_length")
        return [(path, f"at most {most} characters allowed, got {len(value)}")]
    return [(path or "(top level)", err["msg"])]


def error_lines(exc: Exception, schema: type[BaseModel], source: str | None = None) -> list[str]:
    """One printable line ``SOURCE: field.path: message`` per problem of a pydantic
    ValidationError of the model ``schema`` (e.g. :class:`smctrack.Scenario`); without ``source``
    the lines start at the field path.  Another exception gives one line."""
    head = "" if source is None else f"{source}: "
    if isinstance(exc, ScenarioError):
        return [oneline(head + ln) for ln in exc.lines]
    if not isinstance(exc, ValidationError):
        return [oneline(f"{head}{exc}")]
    errors = exc.errors(include_url=False)
    # an array whose items failed is also "too short after validation": its items' lines say it
    within = {tuple(e["loc"][:n]) for e in errors for n in range(len(e["loc"]))}
    errors = [e for e in errors if not (e["type"] == "too_short" and tuple(e["loc"]) in within)]
    lines = (
        oneline(f"{head}{path}: {msg}") for err in errors for path, msg in _error_lines(err, schema)
    )
    return list(dict.fromkeys(lines))  # (the missing items of one array give one line)
