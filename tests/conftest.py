import pytest

from smctrack import RobotParams, builtin_scenario


@pytest.fixture(scope="session")
def paper():
    return builtin_scenario("paper")


@pytest.fixture
def robot():
    return RobotParams()
