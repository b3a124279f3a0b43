"""The public types the type checker sees (``make typecheck``) match what runs."""

import typing

import smctrack as st
from smctrack.model.reference import TRAJECTORIES
from smctrack.studies.scenario import ControllerParams, ReferenceParams


def _members(annotated) -> set:
    return set(typing.get_args(typing.get_args(annotated)[0]))


def test_setup_controller_is_typed_with_the_public_law_base():
    hints = typing.get_type_hints(st.Setup)
    assert hints["controller"] is st.LawParams
    assert st.LawParams.__module__ == "smctrack.control.registry" and "LawParams" in st.__all__
    for spec in st.CONTROLLERS.values():
        assert issubclass(spec.params, st.LawParams)
        assert spec.params().kind == spec.name


def test_law_base_declares_no_runtime_kind_field():
    # ``kind`` is declared on LawParams for the type checker only: a real field there would move
    # it to the front of every law's fields, and so of its table in a dumped scenario
    assert "kind" not in st.LawParams.model_fields
    assert list(st.NFTSMParams.model_fields) == [
        "eta",
        "kappa",
        "lam",
        "p",
        "q",
        "switching",
        "boundary_layer",
        "kind",
        "mu",
        "gamma",
    ]
    assert list(st.CTCParams.model_fields) == ["kind", "kp", "kd"]


def test_scenario_unions_list_every_registered_class():
    assert _members(ReferenceParams) == set(TRAJECTORIES.values())
    assert _members(ControllerParams) == {spec.params for spec in st.CONTROLLERS.values()}
