"""The live view in-process: a Foxglove WebSocket client on the recorder's server subscribes and
receives images and transforms from the bus; nothing is encoded for nobody; the profile keys are
validated."""

from __future__ import annotations

import asyncio
import json
import struct

import numpy as np
import pytest

from flightd.bus import Bus
from flightd.config import load_profile
from flightd.harness import REPO_ROOT
from flightd.msgs import CameraFrame, Odometry
from flightd.record.live import LiveServer
from flightd.record.task import RecorderTask
from flightd.schema import ConfigError

pytestmark = pytest.mark.timeout(60)

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


async def _feed(bus: Bus, stop: asyncio.Event) -> None:
    cam, odo = bus.topic("camera", CameraFrame), bus.topic("odometry", Odometry)
    img = np.full((1080, 1440, 3), 90, np.uint8)
    i = 0
    while not stop.is_set():
        t = i * 0.005
        odo.publish(Odometry(t, (t, 0.0, -1.0), (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3))
        if i % 6 == 0:
            cam.publish(CameraFrame(t, i, img))
        i += 1
        await asyncio.sleep(0.005)


async def test_a_client_subscribes_and_receives_images_and_transforms():
    import websockets

    bus = Bus()
    bus.topic("camera", CameraFrame)
    bus.topic("odometry", Odometry)
    rec = RecorderTask(bus, "unused", ("camera", "odometry"), live=LiveServer(None, "127.0.0.1", 0, 64))  # type: ignore[arg-type]
    port = rec.start_live()
    stop = asyncio.Event()
    feeder = asyncio.create_task(_feed(bus, stop))
    got: dict[str, int] = {}
    try:
        await asyncio.sleep(0.3)
        assert rec.publisher.logged == 0  # serving, nobody subscribed: nothing encoded
        async with websockets.connect(
            f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None
        ) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            subs: dict[int, str] = {}
            async with asyncio.timeout(20):
                while len(got) < 2 or min(got.values()) < 3:
                    m = await ws.recv()
                    if isinstance(m, str):
                        d = json.loads(m)
                        if d["op"] == "advertise":
                            want = [c for c in d["channels"] if c["topic"] in ("/camera", "/tf")]
                            for c in want:
                                subs[len(subs) + 1] = c["topic"]
                                assert c["encoding"] == "protobuf"
                            body = [{"id": k, "channelId": c["id"]} for k, c in zip(subs, want, strict=True)]
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": body}))
                    elif m[0] == 1:
                        topic = subs[struct.unpack_from("<I", m, 1)[0]]
                        got[topic] = got.get(topic, 0) + 1
    finally:
        stop.set()
        await feeder
        await rec.close()
    assert got["/camera"] >= 3 and got["/tf"] >= 3
    assert not rec.recording and rec.status()["live"]["serving"] is False


@pytest.mark.parametrize(
    ("key", "value", "says"),
    [
        ("live.port", "70000", "live.port"),
        ("live.host", "not a host", "live.host"),
        ("live.backlog", "0", "live.backlog"),
    ],
)
def test_live_profile_keys_are_validated(key, value, says):
    section, name = key.split(".")
    with pytest.raises(ConfigError, match=says):
        load_profile(
            REPO_ROOT / "profiles/sitl.yaml", {section: {name: value if name == "host" else int(value)}}
        )


def test_live_is_off_by_default_on_in_sitl_profiles_and_bound_to_loopback():
    assert load_profile(REPO_ROOT / "profiles/hardware.yaml").live.enabled is False
    for name in ("sitl", "sitl_mission", "sitl_perception", "sitl_ardupilot", "sitl_gps_denied"):
        live = load_profile(REPO_ROOT / f"profiles/{name}.yaml").live
        assert live.enabled and live.host == "127.0.0.1", name
