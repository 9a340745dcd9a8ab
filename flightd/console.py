"""`flightctl`: the operator's console.

This first version answers `status`: it connects to a MAVLink endpoint (the autopilot's ground
station link, or a router), listens for the vehicle's and flightd's heartbeats and the vehicle's
position, and prints them (`--json` for scripts). Exit code 0 when the vehicle answered, 1 when
nothing was heard within --timeout, 2 for a usage error. The interactive console, parameters and
commands arrive with the operator-console issue.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from typing import Any

from flightd.link.codec import MavCodec
from flightd.link.flavours import mode_name
from flightd.link.modes import MAV_MODE_FLAG_SAFETY_ARMED
from flightd.link.transport import make_transport
from flightd.link.url import UrlError, parse_url
from flightd.msgs import Autopilot

COMMANDS = ("status",)
MAV_COMP_ID_ONBOARD_COMPUTER = 191


async def status(url: str, timeout_s: float) -> dict[str, Any]:
    codec = MavCodec(255, 190)
    seen: dict[str, Any] = {}

    def on_bytes(data: bytes, peer: Any) -> None:
        for m in codec.decode(data, datagram=transport.datagram, stream=None if transport.datagram else peer):
            t = m.get_type()
            comp = m.get_srcComponent()
            if t == "HEARTBEAT" and comp == 1 and m.autopilot != 8:
                ap = Autopilot.ARDUPILOT if m.autopilot == 3 else Autopilot.PX4
                seen["vehicle"] = {
                    "system": m.get_srcSystem(),
                    "autopilot": str(ap),
                    "mode": mode_name(ap, int(m.custom_mode)),
                    "armed": bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
                    "system_status": int(m.system_status),
                }
            elif t == "HEARTBEAT" and comp == MAV_COMP_ID_ONBOARD_COMPUTER:
                seen["flightd"] = {"system": m.get_srcSystem(), "state": int(m.custom_mode)}
            elif t == "LOCAL_POSITION_NED":
                seen["p_ned_m"] = [round(float(m.x), 3), round(float(m.y), 3), round(float(m.z), 3)]

    transport = make_transport(parse_url(url), on_bytes)
    await transport.start()
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not ("vehicle" in seen and "p_ned_m" in seen):
            # A ground station announces itself so that "answer whoever sends" links talk back.
            transport.send(codec.encode(codec.mav.heartbeat_encode(6, 8, 0, 0, 4, 3)))
            await asyncio.sleep(0.2)
    finally:
        await transport.close()
    seen["link"] = {"url": url, "rx_messages": codec.stats.rx_messages, "rx_errors": codec.stats.rx_errors}
    return seen


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="flightctl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--connect", default="udpin:127.0.0.1:14550", help="MAVLink URL (default: %(default)s)")
    ap.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the vehicle")
    ap.add_argument("command", nargs="?", default="status")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.command not in COMMANDS:
        print(
            f"flightctl: unknown command {args.command!r}; available: {', '.join(COMMANDS)}", file=sys.stderr
        )
        return 2
    try:
        parse_url(args.connect)
    except UrlError as e:
        print(f"flightctl: {e}", file=sys.stderr)
        return 2
    try:
        result = asyncio.run(status(args.connect, args.timeout))
    except OSError as e:
        print(f"flightctl: cannot open {args.connect}: {e.strerror or e}", file=sys.stderr)
        return 1
    ok = "vehicle" in result
    if args.json:
        print(json.dumps(result))
    elif ok:
        v = result["vehicle"]
        print(
            f"vehicle {v['system']} ({v['autopilot']}): mode {v['mode']}, {'armed' if v['armed'] else 'disarmed'}, "
            f"position NED {result.get('p_ned_m')}"
        )
        if "flightd" in result:
            print(f"flightd on system {result['flightd']['system']}: state {result['flightd']['state']}")
    else:
        print(f"flightctl: no vehicle heard on {args.connect} within {args.timeout:g}s", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
