"""systemd service notifications (sd_notify protocol: datagrams on $NOTIFY_SOCKET).

READY=1 once the daemon is up, STATUS=<text> on every control-state change, WATCHDOG=1 every half
watchdog period, but only while the control loop keeps stepping: if the loop stalls, the pings
stop and systemd restarts the service (WatchdogSec= in systemd/flightd.service). Outside systemd
(no NOTIFY_SOCKET) every call is a no-op.
"""

from __future__ import annotations

import os
import socket


class SystemdNotifier:
    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        self.address: str | None = None
        if addr:
            self.address = "\0" + addr[1:] if addr.startswith("@") else addr  # '@' = abstract namespace
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        mine = not pid or pid == str(os.getpid())
        self.watchdog_s: float | None = int(usec) / 1e6 if usec.isdigit() and int(usec) > 0 and mine else None
        self._sock: socket.socket | None = None
        self.sent: list[str] = []

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, *fields: str) -> bool:
        if self.address is None:
            return False
        if self._sock is None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        msg = "\n".join(fields)
        try:
            self._sock.sendto(msg.encode(), self.address)
        except OSError:
            return False  # systemd went away (shutdown): nothing useful to do about it
        self.sent.append(msg)
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", f"STATUS={status}") if status else self.notify("READY=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")


class LoopWatchdog:
    """Gate for WATCHDOG=1 (pure): feed only if the control loop stepped since the last feed."""

    def __init__(self) -> None:
        self._last_steps = -1

    def should_feed(self, loop_steps: int) -> bool:
        alive = loop_steps > self._last_steps
        self._last_steps = loop_steps
        return alive
