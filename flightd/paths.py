"""Where the daemon writes: relative paths of a profile go under systemd's state directory.

A unit with `StateDirectory=flightd` runs with $STATE_DIRECTORY=/var/lib/flightd (the first entry
when several are listed) and, under ProtectSystem=strict, may write nowhere else but the paths it
names; its working directory is /. A relative `record.directory` ("flights") is therefore taken
under $STATE_DIRECTORY when set, and under the working directory otherwise (a shell, the tests).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path


def state_directory(env: Mapping[str, str] = os.environ) -> Path | None:
    """systemd's state directory for this service (its first entry), None outside such a unit."""
    first = env.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(first) if first else None


def under_state_directory(path: str | os.PathLike[str], env: Mapping[str, str] = os.environ) -> Path:
    """`path` itself when absolute or when there is no state directory; else under it."""
    p = Path(path)
    base = state_directory(env)
    return p if p.is_absolute() or base is None else base / p
