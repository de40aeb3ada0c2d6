"""teleopd's thrust model (teleopd.control.thrust_model) checked against the simulated vehicle's motors
(drivers.sim.motors), which are written apart from it: the normalised command the controller sends for
a thrust must fly that thrust on the vehicle."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.sim.motors import MotorModel
from drivers.sim.params import SimParams
from teleopd.config import load_raw
from teleopd.control.thrust_model import ThrustModelParams, normalized_thrust, thrust_from_normalized
from teleopd.wiring import RuntimeParams, build_params

TOLERANCE = 0.01
"""Largest relative error of the thrust flown against the thrust asked for, over the operating range
(1 %: the force observer takes a constant thrust error as an external force, ~0.25 N at hover)."""


@pytest.fixture(scope="module")
def params() -> RuntimeParams:
    return build_params(load_raw())


def worst_relative_error(
    controller: ThrustModelParams, motors: MotorModel, low_n: float, high_n: float
) -> float:
    """max |F_flown - F| / F for F over [low_n, high_n] [N], F_flown = the vehicle's thrust for the
    controller's command."""
    asked = np.linspace(low_n, high_n, 81)
    flown = np.array([motors.thrust_n(normalized_thrust(float(f), controller)) for f in asked])
    return float(np.max(np.abs(flown - asked) / asked))


def test_the_controllers_command_flies_the_thrust_it_asks_for_on_the_default_vehicle(
    params: RuntimeParams,
) -> None:
    # given the shipped controller config and the simulated vehicle at its defaults,
    thrust = params.control.thrust
    motors = MotorModel.from_params(SimParams.defaults().motors)
    # when every thrust of the operating range (the clamps of Eq. (9)) is commanded,
    error = worst_relative_error(
        params.control.thrust_model, motors, thrust.thrust_min_n, thrust.thrust_max_n
    )
    # then the vehicle flies it within the tolerance.
    assert error <= TOLERANCE


def test_a_mis_set_controller_hover_thrust_is_caught(params: RuntimeParams) -> None:
    # given a controller whose hover thrust is set 10 % low (0.45 instead of the vehicle's 0.5),
    thrust = params.control.thrust
    wrong = dataclasses.replace(params.control.thrust_model, hover_thrust_normalized=0.45)
    motors = MotorModel.from_params(SimParams.defaults().motors)
    # when the range is checked, then the vehicle flies ~19 % less than asked: outside the tolerance.
    error = worst_relative_error(wrong, motors, thrust.thrust_min_n, thrust.thrust_max_n)
    assert error > TOLERANCE
    assert error == pytest.approx(1.0 - 0.9**2, rel=1e-6)


def test_a_vehicle_whose_mixer_linearises_thrust_is_caught(params: RuntimeParams) -> None:
    # given a PX4 configured with THR_MDL_FAC 1 on quadratic motors (thrust linear in the command,
    # where the controller's model takes it to be quadratic),
    thrust = params.control.thrust
    motors = dataclasses.replace(MotorModel.from_params(SimParams.defaults().motors), thr_mdl_fac=1.0)
    # then the check fails.
    assert (
        worst_relative_error(params.control.thrust_model, motors, thrust.thrust_min_n, thrust.thrust_max_n)
        > TOLERANCE
    )


@given(st.floats(0.0, 1.0))
def test_thrust_newtons_are_the_inverse_of_teleopds_thrust_model(u: float) -> None:
    params = ThrustModelParams(0.5, 2.5 * 9.81)
    assert normalized_thrust(thrust_from_normalized(u, params), params) == pytest.approx(u, abs=1e-12)
