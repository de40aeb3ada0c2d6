"""Offline replay: a recording's inputs through the estimators, the detector and the phase machine again.

For each control tick of the recording, the inputs the control task consumed are rebuilt from
the recorded topics:

* ``/uam/state``: p, v and attitude as the controller saw them at that tick, whether they were fresh, the
  thrust the autopilot reported flying and the detection observer's own velocity (``v_detect_m_s``, the
  accelerometer-aided one, when recorded: so ``--set detection_velocity...`` does not re-run the aided
  filter, whose mocap and accelerometer inputs are not all recorded);
* ``/uam/command.thrust_n`` of the *previous* tick: the thrust being applied during this one
  (the first tick applies the nominal weight, as the core does), so with the measured attitude
  the applied thrust vector u_c of eq. (10);
* ``/uam/reference.following_vehicle``: teleopd was not steering (the core then follows the vehicle and
  its observers track the reported thrust or hold);
* ``/haptic/state.p_H_m``: the newest haptic sample at or before the tick (the haptic task runs
  first at equal deadlines), giving the operator's velocity command (5); zero while that sample
  says ``homing`` (the device driven to its calibrated home pose commands nothing).

They go through :class:`teleopd.core.ControlCore` itself - the two force observers (10), the
detector (16), the teleop map (5) and the phase machine - with the recording's own config (from its
metadata) overlaid by ``--set`` options. The replayed outputs are compared with the recorded
``/force/estimate``, ``/phase`` and ``/uam/reference``: with the config unchanged they agree exactly
(JSON keeps every float64 bit), so detector settings can be tuned offline on real flight logs.
The controller's own outputs (8)-(11) are computed but not
compared: they could not act on a recorded flight (the thrust fed back is the recorded one).
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from teleopd.config import load_raw
from teleopd.core import ControlCore, ControlInputs
from teleopd.errors import TeleopdError
from teleopd.record.reader import Run
from teleopd.wiring import RuntimeParams, build_params

TOLERANCE = 1e-9
"""Differences at or below this (in the field's unit) count as equal."""


@dataclass
class FieldDiff:
    """How one replayed field differs from the recorded one."""

    topic: str
    field: str
    max_abs_diff: float = 0.0
    first_t_s: float | None = None
    """The first tick where the difference exceeds the tolerance (None: never)."""
    differing_ticks: int = 0

    def observe(self, t_s: float, diff: float) -> None:
        if diff > self.max_abs_diff or math.isnan(diff):
            self.max_abs_diff = diff if not math.isnan(diff) else math.inf
        if diff > TOLERANCE or math.isnan(diff):
            self.differing_ticks += 1
            if self.first_t_s is None:
                self.first_t_s = t_s


@dataclass
class ReplayResult:
    ticks: int
    diffs: list[FieldDiff] = field(default_factory=list)
    recorded_t_e_s: float | None = None
    replayed_t_e_s: float | None = None
    replayed_detections: list[float] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return all(d.differing_ticks == 0 for d in self.diffs)


def _params_from_recording(run: Run, overrides: Sequence[str]) -> RuntimeParams:
    text = run.metadata.get("teleopd", {}).get("config_yaml")
    if not text:
        raise TeleopdError(f"recording {run.path}: no resolved config in its metadata (teleopd.config_yaml)")
    try:
        tree = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise TeleopdError(f"recording {run.path}: its stored config is not valid YAML: {exc}") from exc
    if not isinstance(tree, dict):
        raise TeleopdError(f"recording {run.path}: its stored config is not a mapping")
    # The haptic device is not replayed; its URDF path was relative to the original config's folder.
    tree.pop("haptic", None)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"{run.path.stem}.config.yaml"
        path.write_text(yaml.safe_dump(tree))
        raw = load_raw([path], list(overrides))
        return build_params(raw)


def _vec(msg: dict[str, Any], key: str, topic: str) -> np.ndarray[Any, np.dtype[np.float64]]:
    v = msg.get(key)
    if v is None:
        return np.full(3, np.nan)
    try:
        return np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TeleopdError(f"{topic}.{key} at t={msg.get('t')}: not a numeric vector") from exc


def replay(run: Run, overrides: Sequence[str] = ()) -> ReplayResult:
    """Replay ``run`` (see the module docstring); ``overrides`` are ``key.path=value`` like ``--set``."""
    params = _params_from_recording(run, overrides)
    c = params.control
    states = run.messages.get("/uam/state", [])
    for topic in ("/uam/state", "/uam/command", "/force/estimate", "/phase", "/uam/reference"):
        if not run.messages.get(topic):
            raise TeleopdError(f"recording {run.path}: topic {topic} is missing; replay needs it")
    n = len(states)
    cmds, forces, phases, refs = (
        run.messages["/uam/command"],
        run.messages["/force/estimate"],
        run.messages["/phase"],
        run.messages["/uam/reference"],
    )
    if not (len(cmds) == len(forces) == len(phases) == len(refs) == n):
        raise TeleopdError(f"recording {run.path}: the control topics have different message counts")
    haptic = run.messages.get("/haptic/state", [])
    dt = 1.0 / params.control_hz
    first = states[0]
    core = ControlCore(
        c,
        _vec(first, "p_m", "/uam/state"),
        _vec(first, "v_m_s", "/uam/state"),
        float(_vec(first, "euler_rad", "/uam/state")[2]),
        dt,
    )
    names = [
        ("/force/estimate", "control_n"),
        ("/force/estimate", "detection_n"),
        ("/force/estimate", "rate_n_s"),
        ("/force/estimate", "rate_norm_n_s"),
        ("/uam/reference", "p_d_m"),
        ("/uam/reference", "v_d_m_s"),
        ("/phase", "phase"),
        ("/phase", "t_e"),
    ]
    diffs = {nm: FieldDiff(*nm) for nm in names}
    result = ReplayResult(ticks=n, diffs=list(diffs.values()))
    h = -1
    detections = 0
    for k in range(n):
        st = states[k]
        t = float(st["t"])
        euler = _vec(st, "euler_rad", "/uam/state")
        while h + 1 < len(haptic) and float(haptic[h + 1]["t"]) <= t:
            h += 1
        if h >= 0 and not haptic[h].get("homing", False):
            p_h = _vec(haptic[h], "p_H_m", "/haptic/state")
        else:  # before the first sample, or while the device was driven home: no command
            p_h = np.zeros(3)
        flown = st.get("thrust_flown_normalized")
        if st.get("detection_restarted"):
            core.restart_detection()
        # The same tick as the live core's, on the recorded inputs; the thrust applied during it is the
        # one the recording says was commanded at the previous tick (the live core's own).
        out = core.step(
            ControlInputs(
                t_s=t,
                p_m=_vec(st, "p_m", "/uam/state"),
                v_m_s=_vec(st, "v_m_s", "/uam/state"),
                state_valid=bool(st.get("state_valid", True)),
                euler_rad=euler,
                attitude_valid=bool(st.get("attitude_valid", True)),
                p_h_m=p_h,
                haptic_gripper_rad=0.0,
                haptic_valid=True,
                yaw_cmd_rad=float(euler[2]),
                steering=not refs[k].get("following_vehicle", False),
                thrust_flown_normalized=float(flown) if isinstance(flown, int | float) else math.nan,
                v_detect_m_s=None
                if st.get("v_detect_m_s") is None
                else _vec(st, "v_detect_m_s", "/uam/state"),
            ),
            dt,
        )
        phase = out.phase_state
        det = out.detector
        f_c, f_d = out.f_control_n, out.f_detection_n
        recorded_thrust = cmds[k].get("thrust_n")  # the thrust applied from this tick on
        if isinstance(recorded_thrust, int | float):
            core.set_applied_thrust(float(recorded_thrust))
        if phase.detections > detections:
            detections = phase.detections
            result.replayed_detections.append(t)
        # Compare.
        fr, pr, rr = forces[k], phases[k], refs[k]
        for key, value in (("control_n", f_c), ("detection_n", f_d), ("rate_n_s", det.rate_n_s)):
            diffs[("/force/estimate", key)].observe(t, _maxdiff(value, fr.get(key)))
        diffs[("/force/estimate", "rate_norm_n_s")].observe(
            t, _maxdiff([det.rate_norm_n_s], [fr.get("rate_norm_n_s")])
        )
        diffs[("/uam/reference", "p_d_m")].observe(t, _maxdiff(out.p_d_m, rr.get("p_d_m")))
        diffs[("/uam/reference", "v_d_m_s")].observe(t, _maxdiff(out.v_d_m_s, rr.get("v_d_m_s")))
        diffs[("/phase", "phase")].observe(t, 0.0 if out.phase.value == pr.get("phase") else 1.0)
        t_e = phase.detection.t_e_s if phase.detection is not None else None
        rec_t_e = pr.get("t_e")
        if result.recorded_t_e_s is None and rec_t_e is not None:
            result.recorded_t_e_s = float(rec_t_e)
        if result.replayed_t_e_s is None and t_e is not None:
            result.replayed_t_e_s = t_e
        if (t_e is None) != (rec_t_e is None):
            diffs[("/phase", "t_e")].observe(t, math.inf)
        elif t_e is not None and rec_t_e is not None:
            diffs[("/phase", "t_e")].observe(t, abs(t_e - float(rec_t_e)))
    return result


def _maxdiff(a: Any, b: Any) -> float:
    if b is None:
        return math.inf
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray([math.nan if e is None else e for e in b], dtype=np.float64)
    if x.shape != y.shape:
        return math.inf
    d = np.abs(x - y)
    return float(np.max(d)) if d.size else 0.0


def format_replay(r: ReplayResult) -> str:
    lines = [f"replayed {r.ticks} control ticks through the observers, the detector and the phase machine"]
    te = [
        f"first detection: recorded {_t(r.recorded_t_e_s)}, replayed {_t(r.replayed_t_e_s)}",
        f"replayed detections at: {', '.join(f'{t:.3f} s' for t in r.replayed_detections) or 'none'}",
    ]
    lines += te
    if r.identical:
        lines.append(f"no differences (tolerance {TOLERANCE:g}): the replay reproduces the recording")
        return "\n".join(lines)
    lines.append(f"{'topic.field':<32} {'max |diff|':>12} {'ticks':>7}  first at")
    for d in r.diffs:
        if d.differing_ticks:
            name = f"{d.topic}.{d.field}"
            lines.append(f"{name:<32} {d.max_abs_diff:12.6g} {d.differing_ticks:7d}  {_t(d.first_t_s)}")
    return "\n".join(lines)


def replay_to_dict(r: ReplayResult) -> dict[str, Any]:
    return {
        "ticks": r.ticks,
        "identical": r.identical,
        "recorded_t_e_s": r.recorded_t_e_s,
        "replayed_t_e_s": r.replayed_t_e_s,
        "replayed_detections_s": r.replayed_detections,
        "differences": [
            {
                "topic": d.topic,
                "field": d.field,
                "max_abs_diff": d.max_abs_diff if math.isfinite(d.max_abs_diff) else None,
                "differing_ticks": d.differing_ticks,
                "first_t_s": d.first_t_s,
            }
            for d in r.diffs
            if d.differing_ticks
        ],
    }


def _t(t: float | None) -> str:
    return "none" if t is None else f"{t:.3f} s"
