"""A ground station on the simulator's GCS port, through pymavlink's mavutil: the library MAVProxy
is built on. It must see the vehicle's PX4 mode, its position and its parameters, and switch modes."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from flightd.harness import REPO_ROOT, free_udp_port

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(90)]


def test_mavutil_ground_station_sees_mode_position_params_and_switches_mode():
    gcs, offboard = free_udp_port(), free_udp_port()
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs}", source_system=255)
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flightd",
            "sim",
            "--gcs-port",
            str(gcs),
            "--gcs-bind-port",
            "0",
            "--offboard-port",
            str(offboard),
            "--offboard-bind-port",
            "0",
            "--seed",
            "2",
        ],
        cwd=REPO_ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        hb = master.wait_heartbeat(timeout=20)
        assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        assert mavutil.mode_string_v10(hb) == "LOITER"  # PX4 boots in AUTO.LOITER (Hold)
        pos = master.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10)
        assert pos is not None and abs(pos.z) < 0.1  # on the ground
        # MAVProxy's parameter screen: the whole list arrives, with the count it announces
        master.mav.param_request_list_send(master.target_system, master.target_component)
        names: set[str] = set()
        count = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (count is None or len(names) < count):
            m = master.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
            if m is not None:
                count = m.param_count
                names.add(m.param_id)
        assert count is not None and len(names) == count and "COM_OF_LOSS_T" in names
        # Mode switch as MAVProxy's `mode POSCTL` does it (MAV_CMD_DO_SET_MODE with PX4's custom mode)
        master.set_mode("POSCTL")
        deadline = time.monotonic() + 10
        mode = ""
        while time.monotonic() < deadline and mode != "POSCTL":
            m = master.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if m is not None and m.get_srcComponent() == 1:
                mode = mavutil.mode_string_v10(m)
        assert mode == "POSCTL"
    finally:
        sim.terminate()
        sim.wait(timeout=10)
        master.close()
