"""External disturbances: rectangular pulses on one input channel.

The paper prints tau_d = [10 rectpuls(t - 10, 2); 10 rectpuls(t - 17, 2)] as a 2-vector although
taubar_d = J^T tau_d would need a 3-vector (docs/model.md, "Disturbance").  smctrack therefore
makes the channel explicit:

* ``frame = "reduced"`` (default): the pulses act directly on taubar_d, channel ``u`` as a force
  [N] on the linear-velocity equation, channel ``w`` as a torque [N m] on the angular one;
* ``frame = "wheel"``: the pulses are wheel torques [N m] on channel ``right`` / ``left`` and enter
  as taubar_d = Bbar tau_d (true plant's Bbar).

A pulse is on for start <= t < start + width (MATLAB's rectpuls(t - c, w) is on for
c - w/2 <= t < c + w/2, so the paper's pulses are start = 9 s and 16 s, width = 2 s).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..kernel.jit import piece
from ..kernel.shapes import check_array

__all__ = ["Pulse", "Disturbance"]

CHANNELS = {"reduced": ("u", "w"), "wheel": ("right", "left")}
FRAMES = {"reduced": 0, "wheel": 1}


class Pulse(BaseModel):
    """A rectangular disturbance pulse: ``amplitude`` on ``channel`` for
    ``start`` <= t < ``start`` + ``width`` (times in s).

    ``channel`` is ``"u"`` (force [N]) or ``"w"`` (torque [N m]) in the reduced frame, or
    ``"right"`` / ``"left"`` (wheel torques [N m]) in the wheel frame.

    Examples:
        >>> import smctrack as st
        >>> st.Pulse(start=9.0, width=2.0, channel="u", amplitude=10.0).width
        2.0
    """

    model_config = ConfigDict(frozen=True, extra="forbid")
    start: float = Field(allow_inf_nan=False, description="switch-on time [s]")
    width: float = Field(ge=0, allow_inf_nan=False, description="duration [s]")
    channel: Literal["u", "w", "right", "left"]
    amplitude: float = Field(allow_inf_nan=False, description="N, N m")


class Disturbance(BaseModel):
    """The external disturbance (the ``[disturbance]`` table): pulses in one frame.

    ``frame = "reduced"``: channels u (force [N]) and w (torque [N m]) of the reduced
    dynamics; ``"wheel"``: channels right and left (wheel torques [N m]).  Pulses add up.

    Examples:
        >>> import smctrack as st
        >>> d = st.Disturbance(pulses=[st.Pulse(start=9, width=2, channel="u", amplitude=10)])
        >>> len(d.pulses)
        1
    """

    model_config = ConfigDict(frozen=True, extra="forbid")
    frame: Literal["reduced", "wheel"] = "reduced"
    pulses: tuple[Pulse, ...] = ()

    @model_validator(mode="after")
    def _channels_match_frame(self):
        allowed = CHANNELS[self.frame]
        for i, p in enumerate(self.pulses):
            if p.channel not in allowed:
                raise ValueError(
                    f"pulses[{i}].channel: must be one of {allowed} for frame '{self.frame}', "
                    f"got '{p.channel}'"
                )
        return self

    def as_array(self) -> np.ndarray:
        """(n_pulses, 4) rows of (start, width, channel index, amplitude) for the kernel."""
        allowed = CHANNELS[self.frame]
        rows = [(p.start, p.width, allowed.index(p.channel), p.amplitude) for p in self.pulses]
        return np.array(rows, dtype=float).reshape(-1, 4)

    @property
    def frame_code(self) -> int:
        return FRAMES[self.frame]

    def evaluate(self, t) -> np.ndarray:
        """Channel values at times t, shape (len(t), 2), in this disturbance's own frame."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        arr = self.as_array()
        check_array("pulses", arr, ("p", 4))
        return _pulses_on(t, arr)


@piece
def _pulse_value(t, start, width, channel, amplitude):
    """One pulse (a row of Disturbance.as_array()) at time t, as (channel 0, channel 1)."""
    on = (start <= t) & (t < start + width)
    v = amplitude if on else 0.0
    return (v, 0.0) if channel == 0.0 else (0.0, v)


@piece
def _pulses_at(t, pulses):
    """Sum of the pulses on each of the two channels at time t."""
    d0 = 0.0
    d1 = 0.0
    for i in range(pulses.shape[0]):
        a, b = _pulse_value(t, pulses[i, 0], pulses[i, 1], pulses[i, 2], pulses[i, 3])
        d0 += a
        d1 += b
    return d0, d1


@njit(cache=True, error_model="numpy")
def _pulses_on(t, pulses):
    """:func:`_pulses_at` at each time of the vector t: shape (len(t), 2)."""
    out = np.zeros((t.size, 2))
    for k in range(t.size):
        out[k, 0], out[k, 1] = _pulses_at(t[k], pulses)
    return out
