"""`teleopd emulate --set 'sim.faults=[...]'`: the emulators' world carries the schedule to the wire."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np

from drivers.natnet import build, frames
from drivers.natnet.frame_parse import parse_frame
from drivers.natnet.parse import parse_packet
from drivers.natnet.records import NAT_CONNECT, NAT_FRAMEOFDATA, ParseError

FAULTS = (
    "sim.faults=[{at_s: 1.0, kind: mocap_gap, duration_s: 0.5},"
    " {at_s: 1.8, kind: mocap_offset, offset_m: [50.0, 0.0, 0.0]}]"
)


def test_emulate_applies_sim_faults_from_set_on_the_natnet_wire() -> None:
    # given `teleopd emulate mocap` with a 0.5 s gap at 1 s and one frame 50 m off at 1.8 s
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "teleopd", "emulate", "mocap", "--ephemeral-ports", "--set", FAULTS],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got = []
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().startswith("emulating mocap")
        line = proc.stdout.readline()
        port = int(re.search(r"devices\.mocap\.command_port=(\d+)", line).group(1))  # type: ignore[union-attr]
        # when a client connects and takes the frames for a while
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(2.0)
        sock.sendto(build.build_packet(NAT_CONNECT, build.build_connect("test")), ("127.0.0.1", port))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            data = sock.recv(65536)
            try:
                message_id, payload = parse_packet(data)
            except ParseError:
                continue
            if message_id == NAT_FRAMEOFDATA:
                got.append(parse_frame(payload, (4, 1)))
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0
    finally:
        sock.close()
        if proc.poll() is None:
            proc.kill()
    captures = np.array([f.stamp_mid_exposure_ticks / 1e7 - 1000.0 for f in got])
    x = np.array([frames.position_to_world(b.x_m, b.y_m, b.z_m)[0] for f in got if (b := f.rigid_body(1))])
    # then nothing captured in the gap arrives, frames come before and after it,
    assert not np.any((captures >= 1.0) & (captures < 1.5))
    assert np.any(captures < 0.99) and np.any(captures > 1.5)
    # and exactly one frame, the first captured at or after 1.8 s, is 50 m off
    off = np.flatnonzero(np.abs(x - np.median(x)) > 10.0)
    assert len(off) == 1
    assert captures[off[0]] >= 1.8 - 1e-6 and captures[off[0] - 1] < 1.8 - 1e-6  # ticks: 0.1 us
