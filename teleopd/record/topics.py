"""The public topics of teleopd and their JSON Schemas, as data.

Every message the daemon records is a JSON object on one of these topics, with ``t`` (seconds on the
daemon clock, equal to the MCAP log time in ns / 1e9) first. The schemas are registered in the MCAP file
with schema encoding ``jsonschema`` and message encoding ``json``, which is what Foxglove needs to show and
plot the fields (``/uam/state.p_m[0]``).

The schemas describe; the recorder does not validate messages against them (that would cost time off the
hot path for no gain: the daemon builds its messages from typed records).

Foxglove compatibility shapes them: Foxglove's JSON Schema reader (``parseJsonSchema`` in its
``mcap-support`` package) accepts exactly one type name per field (``"number"``, ``"integer"``,
``"boolean"``, ``"string"``, ``"object"``, ``"array"``; a list such as ``["number", "null"]``, ``anyOf`` or
``"null"`` makes the whole channel undecodable) and needs ``properties`` on every object. So a field that
may be ``null`` keeps its one type and carries the annotation ``"nullable": true`` (the OpenAPI spelling;
plain JSON Schema ignores unknown keywords, so a strict validator would refuse those nulls: the schemas are
for display and for :mod:`teleopd.report`, not for validation), and map-like objects (task names, device
names) have empty ``properties`` plus ``additionalProperties``. :mod:`teleopd.report` counts a ``null`` in
a field without ``"nullable": true`` as a lost value, so the schemas below are also the single list of
nullable fields.

Units are in the field names (``_m``, ``_m_s``, ``_rad``, ``_rad_s``, ``_n``, ``_nm``, ``_n_s``, ``_s``,
``_hz``); positions and velocities are in the world frame W (z up, method.md "Frames"), ``p_H_m`` is in the
haptic base frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

JsonSchema = dict[str, Any]
"""A JSON Schema document as plain data (json.dumps-able)."""


NULLABLE = "nullable"
"""The annotation keyword that marks a field whose value may be ``null`` (see the module docstring)."""


def _with_nullable(schema: JsonSchema, nullable: bool) -> JsonSchema:
    if nullable:
        schema[NULLABLE] = True
    return schema


def is_nullable(schema: Mapping[str, Any]) -> bool:
    """Whether ``schema`` allows ``null`` (the ``"nullable": true`` annotation)."""
    return schema.get(NULLABLE) is True


def number(description: str, *, nullable: bool = False) -> JsonSchema:
    """A JSON number; ``nullable`` also allows ``null``."""
    return _with_nullable({"type": "number", "description": description}, nullable)


def integer(description: str) -> JsonSchema:
    """A JSON integer (counts)."""
    return {"type": "integer", "description": description}


def boolean(description: str) -> JsonSchema:
    """A JSON boolean."""
    return {"type": "boolean", "description": description}


def string(description: str, *, enum: tuple[str, ...] | None = None, nullable: bool = False) -> JsonSchema:
    """A JSON string, optionally one of ``enum``; ``nullable`` also allows ``null``."""
    schema: JsonSchema = {"type": "string", "description": description}
    if enum is not None:
        schema["enum"] = list(enum)
    return _with_nullable(schema, nullable)


def vector(size: int, description: str, *, nullable: bool = False) -> JsonSchema:
    """A fixed-size array of numbers (exactly ``size`` elements); ``nullable`` allows the whole array to
    be ``null`` (its elements are never null when it is present)."""
    schema: JsonSchema = {
        "type": "array",
        "items": {"type": "number"},
        "minItems": size,
        "maxItems": size,
        "description": description,
    }
    return _with_nullable(schema, nullable)


def obj(properties: Mapping[str, JsonSchema], description: str = "") -> JsonSchema:
    """An object whose listed properties are all required (extra properties are allowed so the daemon can
    add fields without breaking older readers)."""
    schema: JsonSchema = {"type": "object", "properties": dict(properties), "required": list(properties)}
    if description:
        schema["description"] = description
    return schema


def dict_of(values: JsonSchema, description: str) -> JsonSchema:
    """An object used as a map from free names (task names, device names) to ``values`` (empty
    ``properties`` so Foxglove accepts it)."""
    return {"type": "object", "properties": {}, "additionalProperties": values, "description": description}


def topic(title: str, properties: Mapping[str, JsonSchema]) -> JsonSchema:
    """The schema of a topic's message: ``t`` first, then ``properties``."""
    schema = obj({"t": number("daemon clock [s]; equals the MCAP log time / 1e9"), **properties})
    schema["title"] = title
    return schema


TOPIC_SCHEMAS: dict[str, JsonSchema] = {
    "/uam/state": topic(
        "teleopd UAM state",
        {
            "p_m": vector(3, "UAM centre-of-mass position p_c in W [m]"),
            "v_m_s": vector(3, "UAM velocity in W [m/s]"),
            "euler_rad": vector(3, "roll, pitch, yaw (ZYX) [rad]"),
            "state_valid": boolean("the mocap pose was fresh (p_m, v_m_s usable this tick)"),
            "attitude_valid": boolean("the autopilot's attitude was fresh (euler_rad usable this tick)"),
            "thrust_flown_normalized": number(
                "collective thrust [0, 1] the autopilot reported flying; null when it reports none",
                nullable=True,
            ),
            "v_detect_m_s": vector(
                3,
                "the detection observer's velocity in W [m/s] (accelerometer-aided, detection_velocity); "
                "null: it used v_m_s (source mocap, or not started)",
                nullable=True,
            ),
            "detection_restarted": boolean(
                "the detection chain restarted this tick (the aided velocity disagreed with the mocap "
                "positions: detection_velocity_reset on /events)"
            ),
            "specific_force_m_s2": vector(
                3,
                "the autopilot's accelerometer, specific force in body FLU [m/s^2] (PX4 HIGHRES_IMU); "
                "null when none was reported",
                nullable=True,
            ),
        },
    ),
    "/uam/reference": topic(
        "teleopd UAM reference",
        {
            "p_d_m": vector(3, "desired position p_c,d in W [m] (Eq. (5) integral or Eq. (17))"),
            "v_d_m_s": vector(3, "desired velocity in W [m/s]"),
            "yaw_d_rad": number("desired yaw [rad]"),
            "following_vehicle": boolean(
                "teleopd not steering (autopilot not in OFFBOARD under its setpoints): p_c,d and yaw_d were "
                "put on the vehicle before this tick"
            ),
        },
    ),
    "/uam/command": topic(
        "teleopd UAM command",
        {
            "thrust_n": number("collective thrust F, Eq. (9) [N]"),
            "thrust_normalized": number("thrust sent to the autopilot, 0..1 [-]"),
            "euler_d_rad": vector(3, "desired roll, pitch, yaw [rad]"),
            "body_rate_d_rad_s": vector(3, "desired body rates, Eq. (11) [rad/s]"),
            "arm_joint_d_rad": vector(3, "UAM arm joint goals, Eq. (6) [rad]"),
        },
    ),
    "/force/estimate": topic(
        "teleopd external force estimate",
        {
            "control_n": vector(3, "control observer force, nu 0.90, Eq. (10), W [N]"),
            "detection_n": vector(3, "detection observer force, nu 0.20, Eq. (10), W [N]"),
            "rate_n_s": vector(3, "Kalman force rate, Eq. (16), W [N/s]"),
            "rate_norm_n_s": number("norm of the force rate [N/s]"),
            "threshold_n_s": number("extraction threshold on the rate norm [N/s]"),
        },
    ),
    "/phase": topic(
        "teleopd phase",
        {
            "mode": string("run mode", enum=("baseline", "proposed")),
            "phase": string("current phase", enum=("nominal", "recovery")),
            "t_e": number("first detection instant t_e [s]; null before it", nullable=True),
            "p_e_m": vector(3, "UAM position at t_e in W [m]; null before t_e", nullable=True),
            "v_e_m_s": vector(3, "UAM velocity at t_e in W [m/s]; null before t_e", nullable=True),
            "steering": boolean("the autopilot flies teleopd's setpoints (armed, OFFBOARD under them)"),
            "took_over": boolean(
                "first tick steered after one that was not (take-over): observers and detector restarted"
            ),
            "detector_armed": boolean("a detection can fire (the detector's quiet time has passed)"),
        },
    ),
    "/haptic/state": topic(
        "teleopd haptic device state",
        {
            "theta_rad": vector(4, "haptic joint angles [rad]"),
            "theta_d_rad": vector(4, "haptic joint goals, Eq. (12)/(18) [rad]"),
            "p_H_m": vector(3, "haptic end-effector displacement, haptic base frame [m]"),
            "tau_ext_hat_nm": vector(4, "operator torque estimate, Eq. (13) [N m]"),
            "gripper_rad": number("haptic gripper angle [rad]"),
            "gripper_d_rad": number("haptic gripper goal, Eq. (15) [rad]"),
            "homing": boolean(
                "driven to its calibrated home pose: p_H commands no UAM velocity yet (Eq. (18) goals)"
            ),
        },
    ),
    "/sim/truth": topic(
        "teleopd simulation truth",
        {
            "p_m": vector(3, "true UAM position in W [m]"),
            "f_ext_n": vector(3, "true external force on the UAM in W [N]"),
            "attached": boolean("the plug is still held by the socket"),
            "t_release": number("instant the plug came out [s]; null before", nullable=True),
        },
    ),
    "/diagnostics/timing": topic(
        "teleopd task timing",
        {
            "tasks": dict_of(
                obj(
                    {
                        "rate_hz": number("measured rate [Hz]"),
                        "lateness_p50_s": number("median wake-up lateness [s]"),
                        "lateness_p99_s": number("99th percentile lateness [s]"),
                        "lateness_max_s": number("maximum lateness [s]"),
                        "overruns": integer("missed deadlines since start"),
                        "phase_error_s": number(
                            "phase-locked task (rates.control_sync): latest phase error [s]; null otherwise",
                            nullable=True,
                        ),
                        "ref_waits": integer(
                            "phase-locked task: ticks that waited for a late pose (rates.control_sync_wait_s)"
                        ),
                        "ref_wait_timeouts": integer("of those, the ones whose pose did not come in time"),
                        "max_gap_s": number("longest time between two successive ticks since start [s]"),
                    }
                ),
                "per task name",
            ),
            "realtime": obj(
                {
                    "policy": string(
                        "the event loop thread's scheduling policy in effect (read back; service.realtime)",
                        enum=("none", "fifo", "rr", "other"),
                    ),
                    "priority": integer("its real-time priority in effect (0 with none)"),
                    "cpus": {
                        "type": "array",
                        "items": {"type": "integer"},
                        "minItems": 1,
                        "description": "the CPUs it may run on (sched_getaffinity; never empty)",
                    },
                },
                "what service.realtime put in effect",
            ),
        },
    ),
    "/diagnostics/devices": topic(
        "teleopd device health",
        {
            "devices": dict_of(
                obj(
                    {
                        "state": string("health", enum=("ok", "degraded", "fault", "lost")),
                        "error": string("last error, null when none", nullable=True),
                    }
                ),
                "per device name",
            )
        },
    ),
    "/autopilot/status": topic(
        "teleopd autopilot link and flight state",
        {
            "connected": boolean("an autopilot heartbeat arrived within the heartbeat timeout"),
            "armed": boolean("the autopilot reports armed"),
            "mode": string("PX4 mode name (OFFBOARD, POSCTL, LOITER, LAND, ...); empty when unknown"),
            "heartbeat_age_s": number("newest heartbeat age [s]; null before the first", nullable=True),
            "offboard_under_control": boolean("armed in OFFBOARD and following teleopd's setpoints"),
            "landed_state": string(
                "landed state the autopilot reports; empty when unknown",
                enum=("", "on_ground", "in_air", "takeoff", "landing"),
            ),
        },
    ),
    "/events": topic(
        "teleopd events (operator commands and their results, mode changes, geofence breaches and the holds "
        "they requested, recorder and device faults)",
        {
            "event": string(
                "what happened, e.g. command, set_mode, recording_error, geofence_breach, geofence_hold, "
                "geofence_inside"
            ),
            "detail": string("the numbers and names that matter, as text"),
            "ok": boolean("the command or action succeeded"),
        },
    ),
}
"""topic -> JSON Schema of its messages."""


def permissive_schema(topic_name: str) -> JsonSchema:
    """The schema registered for a topic not in :data:`TOPIC_SCHEMAS`: any object with a number ``t``."""
    return {
        "title": f"teleopd {topic_name}",
        "type": "object",
        "properties": {"t": number("daemon clock [s]")},
        "additionalProperties": True,
    }


def schema_for(topic_name: str) -> JsonSchema:
    """The schema of ``topic_name``: its entry in :data:`TOPIC_SCHEMAS`, else :func:`permissive_schema`."""
    known = TOPIC_SCHEMAS.get(topic_name)
    return known if known is not None else permissive_schema(topic_name)


def schema_name(topic_name: str) -> str:
    """The MCAP schema name of a topic: ``/uam/state`` -> ``teleopd.uam.state``."""
    return "teleopd" + topic_name.replace("/", ".")
