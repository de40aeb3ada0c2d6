"""What the MAVLink driver asks of PX4 outside the hot path: stream rates, parameters, one-off
messages, and the waits the probe and doctor use.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from typing import Any

import structlog
from pymavlink.dialects.v20 import common as mavlink

from drivers.mavlink.readings import _enum_name

_US_PER_S = 1_000_000.0

PARAM_READ_TIMEOUT_S = 0.5

PARAM_READ_TRIES = 3
"""PARAM_REQUEST_READ: 0.5 s per try, 3 tries (PX4 answers within milliseconds when it has the param)."""

_log = structlog.get_logger("teleopd.mavlink")


class AutopilotRequests:
    """Connect-time configuration and requests: the ATTITUDE, ATTITUDE_TARGET and HIGHRES_IMU stream
    rates, the failsafe parameters read back, PARAM_REQUEST_READ with retries, MAV_CMD_REQUEST_MESSAGE,
    waits for a message or a heartbeat.

    A part of :class:`~drivers.mavlink.autopilot.MavlinkAutopilot` (its base class): it uses the
    driver's state set up in ``MavlinkAutopilot.__init__``; not usable alone.
    """

    # =========================================================================================
    # Connect-time configuration: stream rate, failsafe parameters
    # =========================================================================================
    async def _configure_stream(self) -> None:
        """Ask PX4 for ATTITUDE at ``attitude_rate_hz``, ATTITUDE_TARGET at ``attitude_target_rate_hz`` and
        HIGHRES_IMU at ``imu_rate_hz`` (0: not asked), and read COM_OF_LOSS_T / COM_OBL_RC_ACT (logged).
        Runs in the background after each (re)connection; every wait bounded."""
        try:
            streams = (
                ("ATTITUDE", mavlink.MAVLINK_MSG_ID_ATTITUDE, self.settings.attitude_rate_hz),
                (
                    "ATTITUDE_TARGET",
                    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
                    self.settings.attitude_target_rate_hz,
                ),
                ("HIGHRES_IMU", mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, self.settings.imu_rate_hz),
            )
            for name, msg_id, rate in streams:
                if rate <= 0.0:
                    continue
                ack, tries = await self.command_long(
                    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                    (float(msg_id), _US_PER_S / rate, 0.0, 0.0, 0.0, 0.0, 0.0),
                )
                _log.info(
                    "autopilot_stream_rate",
                    device=self.name,
                    message=name,
                    rate_hz=rate,
                    result=None if ack is None else _enum_name("MAV_RESULT", ack.result, "MAV_RESULT_"),
                    tries=tries,
                )
            loss = await self.read_param("COM_OF_LOSS_T")
            action = await self.read_param("COM_OBL_RC_ACT")
            if loss is not None and math.isfinite(float(loss)) and float(loss) > 0.0:
                self.offboard_loss_timeout_s = float(loss)
            if action is not None:
                self.offboard_loss_action = int(action)
            _log.info(
                "autopilot_failsafe_params",
                device=self.name,
                COM_OF_LOSS_T=loss,
                COM_OBL_RC_ACT=action,
                note=None if loss is not None else "not answered; assuming PX4's default 1.0 s",
            )
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a configuration step must never take the link down
            self._problem("autopilot_configure_failed", error=repr(exc))

    async def read_param(self, name: str) -> float | int | None:
        """One parameter by name with PARAM_REQUEST_READ (index -1), PARAM_READ_TRIES tries of
        PARAM_READ_TIMEOUT_S; None when unanswered. INT32 values decoded bytewise."""
        if self._target is None:
            return None
        for _ in range(PARAM_READ_TRIES):
            if self._closed:
                return None
            fut: asyncio.Future[float | int] = asyncio.get_running_loop().create_future()
            self._param_waiters.setdefault(name, []).append(fut)
            target_system, target_component = self._target_ids()
            self.link.send(
                self._mav.param_request_read_encode(target_system, target_component, name.encode("ascii"), -1)
            )
            try:
                async with asyncio.timeout(PARAM_READ_TIMEOUT_S):
                    return await fut
            except TimeoutError:
                waiters = self._param_waiters.get(name, [])
                if fut in waiters:
                    waiters.remove(fut)
                if not waiters:
                    self._param_waiters.pop(name, None)
        return None

    async def request_message(self, message_id: int, timeout_s: float) -> Any | None:
        """Ask for one message with MAV_CMD_REQUEST_MESSAGE and wait up to ``timeout_s`` for it (None if
        it did not come, or PX4 denied the request)."""
        ack_task = asyncio.create_task(
            self.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, (float(message_id), 0, 0, 0, 0, 0, 0))
        )
        try:
            return await self.wait_message(message_id, timeout_s)
        finally:
            ack_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await ack_task

    async def wait_message(self, message_id: int, timeout_s: float) -> Any | None:
        """The next message ``message_id`` from the autopilot, waiting up to ``timeout_s`` (None if none
        came). Asks for nothing."""
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._message_waiters.setdefault(message_id, []).append(fut)
        try:
            async with asyncio.timeout(timeout_s):
                return await fut
        except TimeoutError:
            return None
        finally:
            waiters = self._message_waiters.get(message_id, [])
            if fut in waiters:
                waiters.remove(fut)
            if not waiters:
                self._message_waiters.pop(message_id, None)

    async def wait_heartbeat(self, timeout_s: float) -> bool:
        """True once a heartbeat from the autopilot has arrived (waits up to ``timeout_s``)."""
        try:
            async with asyncio.timeout(timeout_s):
                await self._heartbeat_seen.wait()
        except TimeoutError:
            return False
        return True
