"""The simulated vehicle's motors (drivers.sim.motors): PX4's mixer, the thrust curve, saturation."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.sim.motors import MotorModel
from drivers.sim.params import SimParams
from teleopd.errors import ConfigError

unit = st.floats(min_value=0.0, max_value=1.0)


def motors(curve: float = 1.0, fac: float = 0.0) -> MotorModel:
    return MotorModel(count=4, thrust_full_command_n=12.0, curve_quadratic_fraction=curve, thr_mdl_fac=fac)


@given(unit, unit, unit)
def test_the_reported_command_is_the_inverse_of_the_thrust_made(u: float, curve: float, fac: float) -> None:
    m = motors(curve, fac)
    assert m.thrust_normalized(m.thrust_n(u)) == pytest.approx(u, abs=1e-9)


@given(unit, unit)
def test_a_thr_mdl_fac_matching_the_motor_curve_makes_thrust_linear_in_the_command(
    u: float, curve: float
) -> None:
    # PX4's reason for THR_MDL_FAC: set to the motors' curve, the setpoint is proportional to thrust.
    m = motors(curve, fac=curve)
    assert m.thrust_n(u) == pytest.approx(u * 48.0, abs=1e-9)


def test_with_px4s_default_mixer_quadratic_motors_make_thrust_in_the_square_of_the_command() -> None:
    m = motors()
    assert m.thrust_n(0.5) == pytest.approx(0.25 * 48.0)
    assert m.thrust_n(1.0) == m.thrust_max_n == 48.0


def test_commands_and_thrusts_saturate_and_nan_makes_no_thrust() -> None:
    m = motors(0.7, 0.3)
    assert m.thrust_n(1.7) == m.thrust_n(1.0) == pytest.approx(48.0)
    assert m.thrust_n(-0.2) == m.thrust_n(math.nan) == 0.0
    assert m.thrust_normalized(100.0) == pytest.approx(1.0)
    assert m.thrust_normalized(-3.0) == m.thrust_normalized(math.nan) == 0.0


def test_the_default_vehicle_hovers_its_true_mass_above_the_nominal_hover_command() -> None:
    # the world is 2.7 kg where the controller assumes 2.5 kg: its hover command is 0.5 sqrt(2.7 / 2.5)
    p = SimParams.defaults()
    m = MotorModel.from_params(p.motors)
    weight_n = p.uam.mass_kg * p.gravity_m_s2
    assert m.hover_thrust_normalized(weight_n) == pytest.approx(0.5 * math.sqrt(2.7 / 2.5), rel=1e-3)


@pytest.mark.parametrize(
    ("mapping", "path"),
    [
        ({"motors": {"count": 0}}, "sim.motors.count"),
        ({"motors": {"thrust_full_command_n": 0.0}}, "sim.motors.thrust_full_command_n"),
        ({"motors": {"curve_quadratic_fraction": 1.5}}, "sim.motors.curve_quadratic_fraction"),
        ({"motors": {"thr_mdl_fac": -0.1}}, "sim.motors.thr_mdl_fac"),
    ],
)
def test_motor_parameters_out_of_bounds_are_refused_naming_the_key(mapping: dict, path: str) -> None:
    with pytest.raises(ConfigError) as err:
        SimParams.from_mapping(mapping, "scenario.yaml")
    assert any(problem.startswith(f"scenario.yaml: {path}: found") for problem in err.value.problems)
