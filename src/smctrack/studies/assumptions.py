"""The ``[assumptions]`` of a tuned scenario say what its written values are.

:func:`smctrack.studies.tune.tuned_scenario` drops the assumptions keyed by a tuned gain
(``controllers.LABEL.FIELD``) for one ``controllers.LABEL`` entry naming the study.  An
assumption can also describe a gain of several laws at once, keyed by the field's name alone
(the realistic scenario's ``boundary_layer``: "phi = 10 for the terminal laws") or by
``controllers.*.FIELD``; :func:`rewrite_tuned` keeps its text for the laws that were not tuned
and says which laws' value the tune replaced.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["rewrite_tuned"]


def rewrite_tuned(tuned: Scenario, fields: dict[str, list[str]]) -> Scenario:
    """``tuned`` with each assumption keyed ``FIELD`` or ``controllers.*.FIELD``, for a FIELD
    that the tune set for some labels (``fields``: label -> the tuned fields), ending with
    "Not for LABELS: smctrack tune set their FIELD (see controllers.LABEL)."."""
    out = dict(tuned.assumptions)
    for key, text in tuned.assumptions.items():
        parts = key.split(".")
        if len(parts) == 1:
            name = parts[0]
        elif len(parts) == 3 and parts[:2] == ["controllers", "*"]:
            name = parts[2]
        else:
            continue
        labels = [lab for lab, fs in fields.items() if name in fs]
        if not labels:
            continue
        see = ", ".join(f"controllers.{lab}" for lab in labels)
        out[key] = (
            f"{text.rstrip()} (Not for {', '.join(labels)}: smctrack tune set their {name}; "
            f"see {see}.)"
        )
    if out == dict(tuned.assumptions):
        return tuned
    return tuned.model_copy(update={"assumptions": out})
