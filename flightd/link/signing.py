"""MAVLink 2 signing: key files, the per-link policy for unsigned input, and the signing state that
must outlive a connection and a restart.

MAVLink 2 signing defends against replay only while timestamps never go back: a receiver keeps the
last timestamp of every stream (link id, system id, component id) and refuses anything not newer,
and a sender never reuses a timestamp. A process that forgets both on restart accepts every frame
captured in the last minute again and may sign with timestamps it already used. `SigningState` is
what has to be remembered; `save_state` / `load_state` keep it in a small JSON file, written
atomically (temporary file, fsync, rename) so a crash leaves the old file or the new one.
`resume_timestamp` is where a restarted sender starts: past everything it saved, plus a margin for
what it signed after its last save.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import os
import stat
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from flightd.log import get_logger

log = get_logger("flightd.signing")

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, origin of the signing timestamp
MSG_ID_RADIO_STATUS = 109  # radios inject it unsigned; the MAVLink signing guide says to accept it
UNITS_PER_S = 100_000  # the signing timestamp counts 10 us
# A restarted sender starts this far past its saved timestamp: more than it can sign between two
# saves (savers save every SAVE_PERIOD_S; a frame bumps the timestamp by one unit only, the rest is
# the clock). Small against the 60 s a receiver allows a new stream to lag, so a restart with a
# correct clock leaves us at most this much ahead of it.
SAVE_PERIOD_S = 2.0
RESTART_MARGIN = 10 * UNITS_PER_S

StreamKey = tuple[int, int, int]  # (link id, system id, component id): a signing "stream"


class SigningError(ValueError):
    pass


class UnsignedPolicy(StrEnum):
    REJECT = "reject"  # only signed frames with a good signature (and RADIO_STATUS) pass
    ACCEPT = "accept"  # unsigned frames pass; signed ones must still verify


@dataclass(frozen=True, slots=True)
class SigningConfig:
    key: bytes
    link_id: int = 0
    sign_outgoing: bool = True
    unsigned: UnsignedPolicy = UnsignedPolicy.REJECT


def load_key(path: str | os.PathLike[str], *, require_private: bool = True) -> bytes:
    """Read a 32-byte signing key: raw 32 bytes, 64 hex characters, or a passphrase (SHA-256, as
    MAVProxy's `signing setup` derives it). Refuses a key file that others can read."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as e:
        raise SigningError(f"signing key {p}: {e.strerror}") from None
    if require_private and st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningError(
            f"signing key {p} is accessible by group/others (mode {stat.S_IMODE(st.st_mode):o}); "
            f"run: chmod 600 {p}"
        )
    raw = p.read_bytes()
    # 32 bytes of binary is a raw key; 32 printable characters is a passphrase (a random key is
    # printable with odds of about 1e-14), so MAVProxy's passphrase keys match.
    if len(raw) == 32 and not (raw.isascii() and raw.decode("ascii").isprintable()):
        return raw
    text = raw.strip()
    if not text:
        raise SigningError(f"signing key {p} is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    return hashlib.sha256(text).digest()


def signing_timestamp_now() -> int:
    """Current signing timestamp: units of 10 us since 2015-01-01."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


@dataclass(slots=True)
class SigningState:
    """What signing must remember: the highest timestamp seen or sent, and each stream's last one."""

    timestamp: int = 0
    streams: dict[StreamKey, int] = field(default_factory=dict)


def resume_timestamp(saved: int, now: int) -> int:
    """The first timestamp a restarted sender may use: never at or before one it may have sent."""
    return max(now, saved + RESTART_MARGIN) if saved > 0 else now


def save_state(path: str | os.PathLike[str], state: SigningState) -> None:
    """Write the state atomically (owner-only file); the previous file survives any failure."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    body = json.dumps(
        {
            "timestamp": state.timestamp,
            "streams": [[*key, ts] for key, ts in sorted(state.streams.items())],
        }
    ).encode()
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(body)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # the rename is durable once its directory is
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def load_state(path: str | os.PathLike[str]) -> SigningState:
    """The saved state; an empty one when there is no file yet. SigningError when it is unreadable."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        return SigningState()
    except OSError as e:
        raise SigningError(f"signing state {p}: {e.strerror}") from None
    try:
        doc = json.loads(raw)
        timestamp = doc["timestamp"]
        streams: dict[StreamKey, int] = {}
        for row in doc.get("streams", []):
            link_id, sysid, compid, ts = row
            values = (link_id, sysid, compid, ts)
            if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values):
                raise ValueError(row)
            streams[(link_id, sysid, compid)] = ts
        if not isinstance(timestamp, int) or isinstance(timestamp, bool) or timestamp < 0:
            raise ValueError(timestamp)
    except (ValueError, TypeError, KeyError, AttributeError):
        raise SigningError(
            f"signing state {p} is not a valid state file; remove it to start afresh "
            "(frames captured in the last minute could then be replayed once)"
        ) from None
    return SigningState(timestamp, streams)


def default_state_path(
    key_file: str | os.PathLike[str], link: str, env: Mapping[str, str] = os.environ
) -> Path:
    """Where a link's signing state lives unless the profile says: the service's state directory
    (systemd's $STATE_DIRECTORY, its first entry), else beside the key file."""
    state_dir = env.get("STATE_DIRECTORY", "").split(":")[0]
    if state_dir:
        return Path(state_dir) / f"{link}_signing_state.json"
    key = Path(key_file)
    return key.with_name(f"{key.name}.{link}_state.json")


class SigningStateKeeper:
    """Keeps one link's signing state on disk: restored at construction (an unreadable file refuses
    start-up there, naming the file), saved at start, every SAVE_PERIOD_S while it changes, at once
    when `save_soon` is set (an accepted signed write), and at close. `codec` is a MavCodec."""

    def __init__(self, path: str | os.PathLike[str] | None, codec: Any) -> None:
        self.path = Path(path) if path is not None else None
        self.codec = codec
        self.saved: SigningState | None = None
        self.save_soon = asyncio.Event()
        if self.path is not None:
            codec.restore_signing_state(load_state(self.path))

    def save_now(self) -> None:
        """Write the state now if it changed since the last save (errors are logged, not raised)."""
        if self.path is None:
            return
        state = self.codec.signing_state()
        if state == self.saved:
            return
        try:
            save_state(self.path, state)
        except OSError as e:
            log.warning("signing state not saved", path=str(self.path), error=str(e))
            return
        self.saved = state

    async def run(self) -> None:
        """Save while running, until cancelled (nothing to do without a path)."""
        if self.path is None:
            return
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.save_soon.wait(), SAVE_PERIOD_S)
            self.save_soon.clear()
            state = self.codec.signing_state()
            if state == self.saved:
                continue
            try:  # fsync can take a while on an SD card: not on the event loop
                await asyncio.to_thread(save_state, self.path, state)
            except OSError as e:
                log.warning("signing state not saved", path=str(self.path), error=str(e))
                continue
            self.saved = state
