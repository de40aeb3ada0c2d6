"""Config loading: the defaults carry the paper's values; bad input names file, key, found, expected."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from teleopd.cli import main
from teleopd.config import _BOUNDED, DEFAULT_CONFIG_PATH, SCHEMA, Section, load_raw, parse_set_option
from teleopd.errors import ConfigError
from teleopd.wiring import build_params


def write(tmp_path: Path, text: str, name: str = "site.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def problems_of(*args: object, **kwargs: object) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_raw(*args, **kwargs)  # type: ignore[arg-type]
    return info.value.problems


def test_defaults_hold_the_papers_tables() -> None:
    v = load_raw().values
    # Table I
    h = v["haptic"]
    assert np.allclose(np.diag(h["m_d"]), [0.2] * 4)
    assert np.allclose(np.diag(h["d_d"]), [0.1, 0.5, 0.1, 0.1])
    assert np.allclose(np.diag(h["k_i"]), [30] * 4)
    assert np.allclose(np.diag(h["k_fb"]), [3, 1, 7.5, 7.5])
    assert np.allclose(np.diag(h["k_recovery"]), [6, 2, 15, 15])
    assert (h["gripper"]["k_d_g"], h["gripper"]["k_fb_g"], h["gripper"]["k_tau"]) == (0.5, 8.0, 15.0)
    # Table II
    u = v["uam"]
    assert np.allclose(u["teleop"]["v_max_m_s"], [0.4] * 3)
    assert np.allclose(u["teleop"]["p_h_max_m"], [0.2] * 3)
    assert v["detector"]["threshold_n_s"] == 7.5
    assert v["recovery"]["duration_s"] == 5.0
    assert (u["nominal_mass_kg"], u["gravity_m_s2"]) == (2.5, 9.81)
    assert np.allclose(np.diag(u["position_control"]["k_p"]), [4, 4, 8])
    assert np.allclose(np.diag(u["position_control"]["k_d"]), [3, 3, 4.8])
    assert np.allclose(np.diag(u["attitude"]["k_r"]), [12, 12, 10])
    assert (v["observers"]["control"]["nu"], v["observers"]["detection"]["nu"]) == (0.9, 0.2)
    assert np.allclose(v["observers"]["control"]["gamma_zeta"], np.eye(3))


def test_every_default_value_has_a_comment() -> None:
    for n, line in enumerate(DEFAULT_CONFIG_PATH.read_text().splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#") or stripped.endswith(":"):
            continue
        assert "#" in line, f"default.yaml line {n} has a value without a comment: {line!r}"


def test_site_file_overlays_one_key_and_keeps_the_rest(tmp_path: Path) -> None:
    site = write(tmp_path, "detector:\n  threshold_n_s: 9.0\n")
    raw = load_raw([site])
    assert raw.values["detector"]["threshold_n_s"] == 9.0
    assert (
        raw.values["detector"]["measurement_noise_n"] == load_raw().values["detector"]["measurement_noise_n"]
    )
    assert raw.sources["detector.threshold_n_s"] == str(site)


def test_set_override_wins_over_files(tmp_path: Path) -> None:
    site = write(tmp_path, "mode: baseline\n")
    assert load_raw([site], ["mode=proposed"]).values["mode"] == "proposed"


@pytest.mark.parametrize(
    ("text", "key", "expected"),
    [
        ("detectr:\n  threshold_n_s: 1\n", "detectr", "unknown key"),
        ("detector:\n  treshold_n_s: 1\n", "detector.treshold_n_s", "unknown key"),
        ("uam:\n  teleop:\n    v_max_m_s: [0.4, 0.4]\n", "uam.teleop.v_max_m_s", "a list of 3 numbers"),
        ("uam:\n  nominal_mass_kg: heavy\n", "uam.nominal_mass_kg", "a finite number"),
        ("haptic:\n  k_fb: [3, 1, -7.5, 7.5]\n", "haptic.k_fb", "positive-definite"),
        (
            "uam:\n  attitude:\n    k_r: [[1, 0, 0], [0, -1, 0], [0, 0, 1]]\n",
            "uam.attitude.k_r",
            "positive-definite",
        ),
        ("uam:\n  attitude:\n    k_r: [[1, 2, 0], [0, 1, 0], [0, 0, 1]]\n", "uam.attitude.k_r", "symmetric"),
        ("observers:\n  detection:\n    nu: 1.0\n", "observers.detection.nu", "open interval (0, 1)"),
        ("observers:\n  control:\n    nu: 0\n", "observers.control.nu", "open interval (0, 1)"),
        ("rates:\n  control_hz: 300\n", "rates.control_hz", "divides rates.base_hz"),
        ("rates:\n  control_sync: vicon\n", "rates.control_sync", "one of 'none', 'mocap'"),
        (
            "rates:\n  control_sync_delay_s: 0.004\n",
            "rates.control_sync_delay_s",
            "less than one control period",
        ),
        ("rates:\n  control_sync_slew: 0\n", "rates.control_sync_slew", "open interval (0, 1)"),
        (
            "rates:\n  control_sync_wait_s: 0.004\n",
            "rates.control_sync_wait_s",
            "less than one control period",
        ),
        ("rates:\n  control_sync_wait_s: -0.001\n", "rates.control_sync_wait_s", "a number in [0, 1] s"),
        ("rates:\n  loop_wait: busy\n", "rates.loop_wait", "one of 'sleep', 'spin'"),
        ("mode: fast\n", "mode", "one of 'proposed', 'baseline'"),
        ("mocap_filter:\n  gate_sigma: 0\n", "mocap_filter.gate_sigma", "a number in (0, 1000] sigma"),
        ("mocap_filter:\n  reacquire_frames: 2.5\n", "mocap_filter.reacquire_frames", "integer"),
        ("mocap_filter:\n  max_speed_m_s: -1\n", "mocap_filter.max_speed_m_s", "a number in (0, 100] m/s"),
        ("recovery:\n  max_entry_speed_m_s: 0\n", "recovery.max_entry_speed_m_s", "a number in (0, 20] m/s"),
        ("recovery:\n  force_compensation: reset\n", "recovery.force_compensation", "one of 'keep', 'zero'"),
        ("recovery:\n  rebase_average_s: 0\n", "recovery.rebase_average_s", "a number in (0, 60] s"),
        ("devices:\n  mocap: {driver: vicon}\n", "devices.mocap.driver", "expected one of"),
        ("uam:\n  teleop:\n    axis_map: [0, 0, 1]\n", "uam.teleop.axis_map", "a permutation"),
        (
            "safety:\n  geofence:\n    max_m: [2.0, 2.0, -0.2]\n",
            "safety.geofence.max_m",
            "empty or inverted on axis z (-0.2 >= -0.2)",
        ),
        (
            "safety:\n  geofence:\n    min_m: [-2.0, 3.0, -0.2]\n",
            "safety.geofence.min_m",
            "empty or inverted on axis y (3 >= 2)",
        ),
        (
            "safety:\n  geofence:\n    min_m: [3, 3, 3]\n    max_m: [1, 1, 1]\n",
            "safety.geofence.max_m",
            "empty or inverted on axis x (3 >= 1), y (3 >= 1), z (3 >= 1)",
        ),
        ("safety:\n  geofence:\n    margin_m: -0.1\n", "safety.geofence.margin_m", "a number in [0, 100] m"),
        ("safety:\n  geofence:\n    margin_m: .nan\n", "safety.geofence.margin_m", "a finite number"),
        (
            "safety:\n  geofence:\n    min_m: [-2.0, .nan, -0.2]\n",
            "safety.geofence.min_m",
            "a list of 3 finite numbers",
        ),
        (
            "safety:\n  geofence:\n    max_m: [2.0, 2.0, .inf]\n",
            "safety.geofence.max_m",
            "a list of 3 finite numbers",
        ),
    ],
)
def test_bad_value_names_file_key_found_and_expected(
    tmp_path: Path, text: str, key: str, expected: str
) -> None:
    site = write(tmp_path, text)
    problems = problems_of([site])
    line = next((p for p in problems if f" {key}:" in p), None)
    assert line is not None, problems
    assert line.startswith(str(site)), line
    assert expected in line, line


def test_all_problems_are_reported_at_once(tmp_path: Path) -> None:
    site = write(
        tmp_path, "detector:\n  treshold_n_s: 1\nobservers:\n  control:\n    nu: 2\nrates:\n  arm_bus_hz: 7\n"
    )
    problems = problems_of([site])
    assert len(problems) == 3, problems


def test_missing_file_is_named(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    problems = problems_of([missing])
    assert str(missing) in problems[0] and "file not found" in problems[0]


def test_malformed_yaml_names_file_and_line(tmp_path: Path) -> None:
    site = write(tmp_path, "detector:\n  threshold_n_s: [1, 2\nmode: x\n")
    problems = problems_of([site])
    assert str(site) in problems[0] and "malformed YAML" in problems[0] and "line" in problems[0]


def test_top_level_must_be_a_mapping(tmp_path: Path) -> None:
    site = write(tmp_path, "- 1\n- 2\n")
    assert "top level must be a mapping" in problems_of([site])[0]


def test_bad_set_option_is_explained() -> None:
    with pytest.raises(ConfigError, match=r"expected key\.path=value"):
        load_raw([], ["detector.threshold_n_s"])


def test_full_matrix_gain_is_accepted(tmp_path: Path) -> None:
    site = write(tmp_path, "uam:\n  attitude:\n    k_r: [[12, 1, 0], [1, 12, 0], [0, 0, 10]]\n")
    k = load_raw([site]).values["uam"]["attitude"]["k_r"]
    assert k.shape == (3, 3) and k[0, 1] == 1.0


def test_defaults_build_every_law_params() -> None:
    params = build_params(load_raw())
    assert params.control.detector.threshold_n_s == 7.5
    assert params.haptic.admittance.d_d.shape == (4, 4)


def test_the_default_geofence_holds_the_plug_pull_arena_and_the_ground() -> None:
    fence = build_params(load_raw()).control.phase.geofence
    assert fence is not None
    # the scenario's points (ground start, hover, socket, the recoveries' overshoot ~0.9 m back along -x)
    # lie inside the box with room, and the ground z = 0 too (so a landed vehicle is no breach)
    # (0.5 m of room on x and y and above; below the ground, room for a landing reference)
    for x, y, z in ([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.95, 0.0, 0.85], [0.6 - 0.9, 0.0, 1.0]):
        assert fence.min_m[0] + 0.5 <= x <= fence.max_m[0] - 0.5
        assert fence.min_m[1] + 0.5 <= y <= fence.max_m[1] - 0.5
        assert fence.min_m[2] < z <= fence.max_m[2] - 0.5
    assert fence.min_m[2] < 0.0 and fence.margin_m > 0.0


def test_check_config_succeeds_on_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(DEFAULT_CONFIG_PATH)]) == 0
    assert "threshold_n_s: 7.5" in capsys.readouterr().out


def test_check_config_fails_naming_a_misspelt_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = write(tmp_path, "recovery:\n  duration_sec: 5\n")
    assert main(["check-config", str(site)]) == 1
    err = capsys.readouterr().err
    assert "recovery.duration_sec" in err and "unknown key" in err and str(site) in err


def test_check_config_reports_a_urdf_that_is_missing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site = write(tmp_path, "haptic:\n  urdf: missing_arm.urdf\n")
    assert main(["check-config", str(site)]) == 1
    assert "missing_arm.urdf" in capsys.readouterr().err


def test_a_bad_sim_key_names_the_scenario_file_that_set_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario = write(tmp_path, "sim:\n  plug:\n    withdrawal_force_n: -1\n", "scenario.yaml")
    assert main(["check-config", str(scenario), "--set", "sim.uam.mas_kg=2"]) == 1
    err = capsys.readouterr().err
    assert f"{scenario}: sim.plug.withdrawal_force_n: found -1" in err
    assert "--set sim.uam.mas_kg: sim.uam.mas_kg: found an unknown key" in err


def test_an_unexpected_failure_is_one_line_and_exit_3(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import teleopd.cli as cli

    def boom(args: object) -> int:
        raise ExceptionGroup("tasks", [ZeroDivisionError("in a tick")])

    monkeypatch.setitem(cli._VERBS, "report", boom)
    assert cli.main(["report", "x.mcap"]) == 3
    err = capsys.readouterr().err
    assert "unexpected ZeroDivisionError: in a tick" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("text", "key", "expected"),
    [
        (
            "haptic:\n  recovery_max_lead_rad: 0\n",
            "haptic.recovery_max_lead_rad",
            "a number in (0, 3.14159] rad",
        ),
        (
            "haptic:\n  observer_reinit_after_s: -0.03\n",
            "haptic.observer_reinit_after_s",
            "a number in (0, 1] s",
        ),
        (
            "haptic:\n  observer_reinit_after_s: 0.002\n",
            "haptic.observer_reinit_after_s",
            "one haptic period",
        ),
        (
            "haptic:\n  observer_reinit_after_s: 0.05\n",
            "haptic.observer_reinit_after_s",
            "1 / max eig(haptic.k_i)",
        ),
        (
            "haptic:\n  k_i: [30, 30, 60, 30]\n",
            "haptic.observer_reinit_after_s",
            "1 / max eig(haptic.k_i) = 0.01667 s",
        ),
    ],
)
def test_bad_haptic_gap_and_lead_keys_name_the_key(
    tmp_path: Path, text: str, key: str, expected: str
) -> None:
    site = write(tmp_path, text)
    problems = problems_of([site])
    line = next((p for p in problems if f" {key}:" in p), None)
    assert line is not None, problems
    assert expected in line, line


def test_the_haptic_gap_and_lead_keys_reach_their_laws() -> None:
    params = build_params(
        load_raw([], ["haptic.recovery_max_lead_rad=0.15", "haptic.observer_reinit_after_s=0.02"])
    )
    assert params.haptic.recovery.max_lead_rad == 0.15
    assert params.haptic.torque_observer.reinit_after_s == 0.02


# --- issue 13 item 9: hardening ---------------------------------------------------------------------


def _leaves(section: Section, prefix: str = "") -> list[tuple[str, object]]:
    out: list[tuple[str, object]] = []
    for key, sub in section.fields.items():
        if isinstance(sub, Section):
            out += _leaves(sub, f"{prefix}{key}.")
        else:
            out.append((f"{prefix}{key}", sub))
    return out


def test_every_numeric_key_of_the_schema_has_a_bound() -> None:
    numeric = [(path, leaf) for path, leaf in _leaves(SCHEMA) if leaf in _BOUNDED]
    assert len(numeric) > 60, "the walk found the numeric leaves"
    unbounded = [path for path, leaf in numeric if not _BOUNDED[leaf]]  # type: ignore[index]
    assert unbounded == [], f"numeric keys without a physical bound: {unbounded}"


@pytest.mark.parametrize(
    ("option", "key", "expected"),
    [
        (
            "uam.nominal_mass_kg=1e308",
            "uam.nominal_mass_kg",
            "found 1e+308, expected a number in (0, 200] kg",
        ),
        ("uam.teleop.v_max_m_s=[1e300, 0.4, 0.4]", "uam.teleop.v_max_m_s", "each in (0, 20] m/s"),
        (
            "recovery.duration_s=1000000000",
            "recovery.duration_s",
            "found 1000000000, expected a number in (0, 60] s",
        ),
        ("rates.base_hz=1000000000000000000000000000000", "rates.base_hz", "an integer in [1, 10000] Hz"),
        ("uam.gravity_m_s2=0.0", "uam.gravity_m_s2", "a number in [1, 30] m/s^2"),
        ("haptic.k_i=[1e9, 30, 30, 30]", "haptic.k_i", "each in (0, 10000] 1/s"),
        ("safety.geofence.max_m=[1e12, 2, 2.5]", "safety.geofence.max_m", "each in [-1000, 1000] m"),
        ("service.stop_timeout_s=1e9", "service.stop_timeout_s", "(0, 3600] s"),
    ],
)
def test_absurd_values_are_refused_naming_key_value_and_bound(option: str, key: str, expected: str) -> None:
    problems = problems_of([], [option])
    line = next((p for p in problems if f" {key}:" in p), None)
    assert line is not None, problems
    assert expected in line, line


def test_a_full_matrix_gain_is_bounded_by_its_largest_eigenvalue() -> None:
    problems = problems_of([], ["uam.attitude.k_r=[[1e6, 0, 0], [0, 1, 0], [0, 0, 1]]"])
    assert any("uam.attitude.k_r" in p and "eigenvalues in (0, 1000] 1/s" in p for p in problems), problems


@pytest.mark.parametrize(
    ("text", "line", "key"),
    [
        ("mode: baseline\nmode: proposed\n", 2, "mode"),
        (
            "detector:\n  threshold_n_s: 8\n  rearm_below_n_s: 3\n  threshold_n_s: 9\n",
            4,
            "detector.threshold_n_s",
        ),
        ("sim:\n  a:\n    - {x: 1, x: 2}\n", 3, "sim.a[0].x"),
    ],
)
def test_a_duplicate_key_is_an_error_naming_file_line_and_key(
    tmp_path: Path, text: str, line: int, key: str
) -> None:
    site = write(tmp_path, text)
    (problem,) = problems_of([site])
    assert problem.startswith(f"{site}: line {line}: {key}: duplicate key"), problem


def test_aliases_and_anchors_are_refused_before_expansion(tmp_path: Path) -> None:
    laughs = "a0: &a0 [" + ", ".join(["lol"] * 10) + "]\n"
    laughs += "".join(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]\n" for i in range(1, 9))
    site = write(tmp_path, laughs)  # 10^9 "lol"s once expanded
    (problem,) = problems_of([site])
    assert problem == f"{site}: line 1: aliases/anchors are not allowed in teleopd config", problem
    (problem,) = problems_of([write(tmp_path, "sim:\n  a: 1\n  b: *a\n", "alias.yaml")])
    assert "line 3: aliases/anchors are not allowed in teleopd config" in problem


def test_a_file_over_1_mb_is_refused(tmp_path: Path) -> None:
    site = write(tmp_path, "# padding\n" * 120_000)
    (problem,) = problems_of([site])
    assert problem.startswith(f"{site}: 1200000 bytes, more than the 1048576 (1 MB)"), problem


def test_deep_nesting_is_refused_with_a_clear_message(tmp_path: Path) -> None:
    site = write(tmp_path, "sim:\n  x: " + "[" * 20_000 + "]" * 20_000 + "\n")
    (problem,) = problems_of([site])
    assert problem == (
        f"{site}: line 2: nested deeper than 32 levels of mappings/lists; teleopd config is a few levels deep"
    ), problem
    with pytest.raises(ConfigError, match="nested deeper than 32"):
        parse_set_option("sim.x=" + "{a: " * 20_000 + "1" + "}" * 20_000)


@pytest.mark.parametrize(
    ("literal", "value"), [("1e-3", 1e-3), ("2E5", 2e5), ("1.5e3", 1500.0), (".5e-2", 0.005)]
)
def test_exponent_forms_read_as_numbers_in_files_and_set(tmp_path: Path, literal: str, value: float) -> None:
    site = write(tmp_path, f"detector:\n  rate_process_noise_n2_s3: {literal}\n")
    assert load_raw([site]).values["detector"]["rate_process_noise_n2_s3"] == value
    assert parse_set_option(f"detector.measurement_noise_n={literal}") == (
        "detector.measurement_noise_n",
        value,
    )
    assert yaml.safe_load("1e-3") == "1e-3", "the plain SafeLoader keeps its own resolvers"


@pytest.mark.parametrize("digits", [400, 5000])
def test_a_huge_number_is_a_config_error_not_a_traceback(tmp_path: Path, digits: int) -> None:
    huge = "9" * digits
    for option in (
        f"uam.nominal_mass_kg={huge}",
        f"uam.teleop.v_max_m_s=[{huge}, 1, 1]",
        f"haptic.k_i=[{huge}, 1, 1, 1]",
    ):
        problems = problems_of([], [option])
        assert all(len(p) < 1000 for p in problems), problems
    site = write(tmp_path, f"rates:\n  base_hz: {huge}\n")
    problems = problems_of([site])
    assert any("rates.base_hz" in p or "cannot be read" in p for p in problems), problems


def test_a_recording_dir_that_is_a_file_is_caught_by_check_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a_file = tmp_path / "recordings"
    a_file.write_text("not a directory")
    for configured in (a_file, a_file / "sub"):
        assert main(["check-config", "--set", f"service.recording_dir={configured}"]) == 1
        err = capsys.readouterr().err
        assert "service.recording_dir" in err and "a file, not a directory" in err, err
    assert main(["check-config", "--set", f"service.recording_dir={tmp_path / 'new' / 'dir'}"]) == 0


@pytest.mark.parametrize(
    ("driver", "key"),
    [
        ("devices.mocap.driver=natnet", "devices.mocap.connect_timeout_s"),
        ("devices.autopilot.driver=mavlink", "devices.autopilot.heartbeat_timeout_s"),
        ("devices.haptic_bus.driver=dynamixel", "devices.haptic_bus.reply_timeout_s"),
    ],
)
def test_a_400_digit_driver_option_is_refused_at_load_not_an_overflow_in_the_driver(
    capsys: pytest.CaptureFixture[str], driver: str, key: str
) -> None:
    # given a driver whose settings are validated by drivers/*/settings.py
    code = main(["check-config", "--set", driver, "--set", f"{key}={'9' * 400}"])
    # then a config error (exit 1) naming the key, not "unexpected OverflowError"
    err = capsys.readouterr().err
    assert code == 1, err
    assert f"--set {key}: line 1: (value): an integer of 400 digits" in err, err


@pytest.mark.parametrize(
    ("driver", "option", "expected"),
    [
        ("devices.mocap.driver=natnet", "devices.mocap.lost_after_s=1e9", "a number of seconds in (0, 3600]"),
        ("devices.mocap.driver=natnet", "devices.mocap.connect_tries=1000000", "an integer 1-100"),
        (
            "devices.autopilot.driver=mavlink",
            "devices.autopilot.command_timeout_s=1e9",
            "a number in (0, 60]",
        ),
        (
            "devices.autopilot.driver=mavlink",
            "devices.autopilot.attitude_rate_hz=1e30",
            "a number in [0, 1000]",
        ),
        ("devices.haptic_bus.driver=dynamixel", "devices.haptic_bus.fault_after_s=1e9", "> 0 and <= 10"),
        (
            "devices.haptic_bus.driver=dynamixel",
            "devices.haptic_bus.offset_rad=[1e9, 0, 0, 0, 0]",
            "<= 6.28319",
        ),
    ],
)
def test_absurd_driver_options_are_refused_by_their_driver_naming_the_bound(
    capsys: pytest.CaptureFixture[str], driver: str, option: str, expected: str
) -> None:
    code = main(["check-config", "--set", driver, "--set", option])
    err = capsys.readouterr().err
    assert code == 1, err
    line = next((ln for ln in err.splitlines() if option.partition("=")[0] in ln), "")
    assert expected in line, err


def test_a_config_error_keeps_its_problems_across_a_process_boundary() -> None:
    # A sweep's or a benchmark's worker process raises it; the parent gets it pickled. Before, the
    # joined message was passed back as ``problems`` and came out one character per line.
    import pickle

    problems = ["a.yaml: detector.threshold_n_s: found -1, expected > 0", "a.yaml: mode: unknown"]
    back = pickle.loads(pickle.dumps(ConfigError(problems)))
    assert isinstance(back, ConfigError)
    assert back.problems == problems
    assert str(back) == "\n".join(problems)
