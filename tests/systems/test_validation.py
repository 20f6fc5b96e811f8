"""One message convention for config checks: the owner, the field, the expectation, the value."""

import pytest
from pydrake.systems.analysis import SimulatorConfig

from diagrams.builders import check_simulator_config
from systems.validation import check_choice, check_positive


def test_check_positive_names_the_first_bad_field():
    check_positive("Owner", a=1.0, b=1e-9)
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match=r"Owner\.b must be finite and > 0, got"):
            check_positive("Owner", a=1.0, b=bad)


def test_check_choice_names_the_field_and_the_choices():
    check_choice("Owner", "kind", "a", ("a", "b"))
    with pytest.raises(ValueError, match=r"Owner\.kind must be one of \('a', 'b'\), got 'c'"):
        check_choice("Owner", "kind", "c", ("a", "b"))


def test_a_bad_simulator_config_names_drakes_field():
    check_simulator_config(SimulatorConfig())
    with pytest.raises(ValueError, match="SimulatorConfig.integration_scheme"):
        check_simulator_config(SimulatorConfig(integration_scheme="euler_forward"))
    with pytest.raises(ValueError, match="SimulatorConfig.max_step_size"):
        check_simulator_config(SimulatorConfig(max_step_size=0.0))
