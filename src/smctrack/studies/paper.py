"""The seed paper's study as data: the laws it compares and its Table I, as printed.

One place for what the paper fixes (not smctrack's choices): :mod:`.reproduce` checks that a
scenario has these controllers, :mod:`.claims` compares the proposed law with the others and
:mod:`smctrack.output.report` prints Table I beside smctrack's values.  Imports nothing from
smctrack, so every module may use it.
"""

from __future__ import annotations

__all__ = [
    "PROPOSED",
    "BASELINES",
    "PAPER_CONTROLLERS",
    "TABLE_I_ORDER",
    "TABLE_I_COLUMNS",
    "PAPER_TABLE_I",
]

#: the law the paper proposes (T-NTSM) and the two it is compared with (controller labels)
PROPOSED = "tntsm"
BASELINES = ("ntsm", "nftsm")

#: the controllers (labels) the paper study compares, in the order the paper introduces them
PAPER_CONTROLLERS = (*BASELINES, PROPOSED)

#: the rows of Table I as the paper prints them
TABLE_I_ORDER = ("tntsm", "nftsm", "ntsm")

#: the columns of Table I (metric keys of :data:`smctrack.engine.metrics.METRICS`)
TABLE_I_COLUMNS = ("iae_u", "iae_w", "isv_l", "isv_r")

#: Table I of the paper, as printed (IAE of u_d - u and w_d - w; ISV of tau_l and tau_r)
PAPER_TABLE_I = {
    "tntsm": {"iae_u": 0.8925, "iae_w": 1.8655, "isv_l": 1.0355, "isv_r": 1.0626},
    "nftsm": {"iae_u": 1.0303, "iae_w": 2.1725, "isv_l": 1.4067, "isv_r": 1.7621},
    "ntsm": {"iae_u": 1.1136, "iae_w": 2.6163, "isv_l": 1.5296, "isv_r": 1.8132},
}
