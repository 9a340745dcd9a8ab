"""MAVLink 2 signing: key files and the per-link policy for unsigned input."""

from __future__ import annotations

import hashlib
import os
import stat
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, origin of the signing timestamp
MSG_ID_RADIO_STATUS = 109  # radios inject it unsigned; the MAVLink signing guide says to accept it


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
