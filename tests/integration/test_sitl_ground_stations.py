"""SITL: three ground stations on the daemon's operator link at once, as a MAVLink router serves them.

MAVProxy (the real mavproxy.py, no option but --master), flightctl (its own process per command)
and a plain pymavlink client posing as QGroundControl (system 255, component 190, 1 Hz GCS
heartbeats; QGroundControl itself cannot run headless here) all talk to one udpin link. Each hears
flightd's heartbeats and telemetry; `flightctl param list --json` completes while MAVProxy is
attached; MAVProxy's param commands work; and a reply goes to the station that asked only: the
QGC client hears no COMMAND_ACK or refusal it did not ask for. On a signed link (unsigned input
rejected) MAVProxy and flightctl with the key work side by side and the unsigned client hears nothing.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from flightd.harness import SitlPorts, start_daemon, start_sim

from .test_sitl_mavproxy import SIGNING_PASSPHRASE, STEP_TIMEOUT_S, MavProxy, start_signed_operator_link
from .test_sitl_operator import HOLD_PLAN, flightctl

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(300)]

FLIGHTD_COMP = 191


class PoseAsQgc(asyncio.DatagramProtocol):
    """What QGroundControl does on a UDP link: a GCS heartbeat every second, and it keeps what it hears."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        self.heard: list[Any] = []
        self._tr: asyncio.DatagramTransport | None = None
        self._beat: asyncio.Task[None] | None = None
        self.peer = ("127.0.0.1", 0)

    async def open(self, port: int) -> None:
        loop = asyncio.get_running_loop()
        self.peer = ("127.0.0.1", port)
        self._tr, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        self._beat = asyncio.create_task(self._heartbeats())

    async def _heartbeats(self) -> None:
        while True:
            self.send(self.mav.heartbeat_encode(6, 8, 0, 0, 4, 3))
            await asyncio.sleep(1.0)

    def send(self, msg: Any) -> None:
        assert self._tr is not None
        self._tr.sendto(bytes(msg.pack(self.mav)), self.peer)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.heard.extend(m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")

    def count(self, kind: str, after: int = 0) -> int:
        return sum(
            1 for m in self.heard[after:] if m.get_type() == kind and m.get_srcComponent() == FLIGHTD_COMP
        )

    async def wait_count(self, kind: str, n: int, after: int = 0) -> None:
        async with asyncio.timeout(STEP_TIMEOUT_S):
            while self.count(kind, after) < n:
                await asyncio.sleep(0.1)

    def close(self) -> None:
        if self._beat is not None:
            self._beat.cancel()
        if self._tr is not None:
            self._tr.close()


async def test_mavproxy_flightctl_and_a_qgc_client_share_the_operator_link(tmp_path: Path) -> None:
    ports = SitlPorts.pick()
    sim = await start_sim(ports, speed=1.0, seed=7)
    daemon = await start_daemon(ports, overrides=(HOLD_PLAN, "control.auto_engage=false"))
    url = f"udpout:127.0.0.1:{ports.operator}"
    qgc = PoseAsQgc()
    mavproxy: MavProxy | None = None
    try:
        await daemon.wait_event("operator link open", 30)
        await daemon.wait_event("odometry streaming", 60)
        await qgc.open(ports.operator)
        mavproxy = await MavProxy.start(url, tmp_path)
        await mavproxy.wait_for(r"Received \d+ parameters")
        # All attached: the QGC client hears heartbeats and telemetry
        mark = len(qgc.heard)
        await qgc.wait_count("HEARTBEAT", 2, after=mark)
        await qgc.wait_count("NAMED_VALUE_FLOAT", 4, after=mark)
        # flightctl lists every parameter while MAVProxy and the QGC client are attached
        rc, out, err = await flightctl(url, "param", "list", "--json")
        assert rc == 0, err
        names = [r["name"] for r in json.loads(out)]
        assert "CTL_KP_POS" in names
        # flightctl is refused a value: the reason is flightctl's alone
        qgc_mark = len(qgc.heard)
        rc, out, err = await flightctl(url, "param", "set", "LIM_MAX_ACC", "99")
        assert rc == 1 and "outside" in err, (out, err)
        # MAVProxy still has its link: param set / show work
        mavproxy.send("param set CTL_KD_VEL 2.7")
        await daemon.wait_event("parameter set", STEP_TIMEOUT_S, name="CTL_KD_VEL")
        assert await mavproxy.shown_value("CTL_KD_VEL", 2.7) == pytest.approx(2.7)
        mark = mavproxy.mark()
        mavproxy.send("param show CTL_KP_POS")
        await mavproxy.wait_for(r"\bCTL_KP_POS\s+\S", after=mark)
        assert not any(re.search(r"\bno link\b|link \d+ down", line, re.I) for line in mavproxy.lines), (
            mavproxy.lines
        )
        # Replies went to the asker only: the QGC client heard no refusal and no PARAM_VALUE flood
        refusals = [
            m for m in qgc.heard[qgc_mark:] if m.get_type() == "STATUSTEXT" and "LIM_MAX_ACC" in str(m.text)
        ]
        assert refusals == []
        assert qgc.count("PARAM_VALUE", qgc_mark) <= 2  # the accepted CTL_KD_VEL change, announced
        # and it still hears the daemon
        mark = len(qgc.heard)
        await qgc.wait_count("HEARTBEAT", 2, after=mark)
        # the QGC client's own request is answered to it
        mark = len(qgc.heard)
        qgc.send(qgc.mav.param_request_read_encode(1, FLIGHTD_COMP, b"CTL_KD_VEL", -1))
        await qgc.wait_count("PARAM_VALUE", 1, after=mark)
    finally:
        qgc.close()
        if mavproxy is not None:
            await mavproxy.stop()
        await daemon.stop()
        await sim.stop()


async def test_on_a_signed_link_an_unsigned_qgc_client_gets_nothing_while_signed_stations_work(
    tmp_path: Path,
) -> None:
    passphrase = SIGNING_PASSPHRASE
    ports, sim, daemon = await start_signed_operator_link(tmp_path)
    url = f"udpout:127.0.0.1:{ports.operator}"
    qgc = PoseAsQgc()  # unsigned
    mavproxy: MavProxy | None = None
    try:
        await daemon.wait_event("operator link open", 30)
        await daemon.wait_event("odometry streaming", 60)
        await qgc.open(ports.operator)
        mavproxy = await MavProxy.start(url, tmp_path, "--cmd", f"signing key {passphrase}")
        await mavproxy.wait_for(r"Received \d+ parameters")
        # flightctl with the key lists the parameters while MAVProxy is attached
        rc, out, err = await flightctl(
            url, "--key", str(tmp_path / "operator.key"), "param", "list", "--json"
        )
        assert rc == 0, err
        assert "CTL_KP_POS" in [r["name"] for r in json.loads(out)]
        mavproxy.send("param set CTL_KD_VEL 2.7")
        await daemon.wait_event("parameter set", STEP_TIMEOUT_S, name="CTL_KD_VEL")
        assert await mavproxy.shown_value("CTL_KD_VEL", 2.7) == pytest.approx(2.7)
        # The unsigned QGC client, sending heartbeats all along, heard nothing at all
        qgc.send(qgc.mav.param_request_list_encode(1, FLIGHTD_COMP))
        await asyncio.sleep(2.0)
        assert qgc.heard == []
    finally:
        qgc.close()
        if mavproxy is not None:
            await mavproxy.stop()
        await daemon.stop()
        await sim.stop()
