"""The ``[plant]`` table: which plant the closed loop drives (the reduced model or MuJoCo) and
the MuJoCo model's settings.  The engine itself is in :mod:`smctrack.engine.simulate_mujoco`; this
module needs pydantic only, so that :class:`smctrack.Setup` can hold the table without importing
it."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["PlantParams", "plant_problems"]

_STRICT = ConfigDict(frozen=True, extra="forbid")


class PlantParams(BaseModel):
    """The ``[plant]`` table: which plant the closed loop drives, and the MuJoCo model's
    contact, integration and environment settings (used with ``kind = "mujoco"`` only).

    Examples:
        >>> import smctrack as st
        >>> st.PlantParams(kind="mujoco", friction=0.3).kind
        'mujoco'
    """

    model_config = _STRICT
    kind: Literal["reduced", "mujoco"] = Field("reduced", description="the plant")
    timestep: float = Field(5e-4, gt=0, le=0.01, allow_inf_nan=False, description="engine step [s]")
    integrator: Literal["Euler", "implicitfast", "implicit", "RK4"] = "implicitfast"
    friction: float = Field(
        1.0, gt=0, le=100, allow_inf_nan=False, description="wheel-floor sliding friction"
    )
    torsional_friction: float = Field(
        0.0, ge=0, le=1, allow_inf_nan=False, description="[m]; > 0 adds it (condim 4)"
    )
    rolling_friction: float = Field(
        0.0, ge=0, le=1, allow_inf_nan=False, description="[m]; > 0 adds it (condim 6)"
    )
    contact_timeconst: float = Field(
        0.005, gt=0, le=1, allow_inf_nan=False, description="contact softness: solref[0] [s]"
    )
    contact_dampratio: float = Field(
        1.0, gt=0, le=10, allow_inf_nan=False, description="contact damping ratio: solref[1]"
    )
    caster_radius: float = Field(0.05, gt=0, le=1, allow_inf_nan=False, description="[m]")
    caster_height: float = Field(
        0.05,
        gt=0,
        le=1,
        allow_inf_nan=False,
        description="height of the caster's centre above the floor, chassis level [m]",
    )
    caster_x: float = Field(
        0.6, ge=-10, le=10, allow_inf_nan=False, description="caster ahead of the axle [m]"
    )
    caster_friction: float = Field(
        0.0, ge=0, le=100, allow_inf_nan=False, description="0: frictionless caster"
    )
    payload_mass: float = Field(0.0, ge=0, le=1e4, allow_inf_nan=False, description="[kg]")
    payload_x: float = Field(0.0, ge=-10, le=10, allow_inf_nan=False, description="[m]")
    payload_y: float = Field(0.0, ge=-10, le=10, allow_inf_nan=False, description="[m]")
    slope: float = Field(
        0.0, ge=-0.5, le=0.5, allow_inf_nan=False, description="floor incline [rad], uphill +x"
    )
    settle: float = Field(
        0.5, ge=0, le=10, allow_inf_nan=False, description="zero-torque settling before t0 [s]"
    )

    def substeps(self, period: float) -> int:
        """Engine steps per control period (``ValueError`` unless the timestep divides it)."""
        n = round(period / self.timestep)
        if n < 1 or abs(n * self.timestep - period) > 1e-9 * period:
            raise ValueError(
                f"timestep: must divide control.period = {period:g} s into a whole number of "
                f"engine steps, got {self.timestep:g} s ({period / self.timestep:.6g} steps)"
            )
        return n


def plant_problems(plant: PlantParams, period: float) -> list[tuple[str, str]]:
    """Conditions between ``[plant]`` and the control period (field path, message), for the
    scenario's cross-field checks; none for the reduced plant."""
    if plant.kind != "mujoco":
        return []
    out = []
    try:
        plant.substeps(period)
    except ValueError as exc:
        out.append(("plant.timestep", str(exc).removeprefix("timestep: ")))
    if plant.caster_radius > plant.caster_height * (1 + 1e-9):
        out.append(
            (
                "plant.caster_radius",
                f"must be <= plant.caster_height = {plant.caster_height:g} m (a larger caster "
                "reaches below the floor the wheels stand on and lifts the chassis off their "
                f"level), got {plant.caster_radius:g}",
            )
        )
    if plant.contact_timeconst < 2 * plant.timestep:
        out.append(
            (
                "plant.contact_timeconst",
                f"must be >= 2 x plant.timestep = {2 * plant.timestep:g} s (MuJoCo cannot "
                f"resolve a stiffer contact), got {plant.contact_timeconst:g}",
            )
        )
    return out
