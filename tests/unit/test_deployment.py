"""What a deployed daemon (systemd unit, profiles/hardware.yaml) needs: a writable recording
directory under ProtectSystem=strict, and an operator link flightctl can reach, signed."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from flightd.app import build
from flightd.config import Profile, load_profile
from flightd.console import console_url
from flightd.harness import REPO_ROOT
from flightd.link.url import Scheme, parse_url
from flightd.paths import under_state_directory
from flightd.schema import load

HARDWARE = REPO_ROOT / "profiles" / "hardware.yaml"


def test_a_relative_path_goes_under_the_state_directory_when_systemd_sets_one() -> None:
    env = {"STATE_DIRECTORY": "/var/lib/flightd:/var/lib/other"}
    assert under_state_directory("flights", env) == Path("/var/lib/flightd/flights")
    assert under_state_directory("/data/flights", env) == Path("/data/flights")
    assert under_state_directory("flights", {}) == Path("flights")


def test_the_daemon_records_under_the_state_directory_by_default(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Under the unit (ProtectSystem=strict, working directory /) "flights" alone is not writable
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    app = build(Profile())
    assert app.recorder is not None
    assert app.recorder.dir == tmp_path / "flights"
    monkeypatch.delenv("STATE_DIRECTORY")
    assert build(Profile()).recorder.dir == Path("flights")  # type: ignore[union-attr]
    absolute = load(Profile, {"record": {"directory": str(tmp_path / "rec")}})
    monkeypatch.setenv("STATE_DIRECTORY", "/elsewhere")
    assert build(absolute).recorder.dir == tmp_path / "rec"  # type: ignore[union-attr]


def test_the_hardware_profile_serves_a_signed_operator_link_flightctl_can_reach(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    p = load_profile(HARDWARE)
    op = p.operator
    assert op.enabled
    url = parse_url(op.url)
    assert url.scheme is Scheme.UDPIN and url.host == "0.0.0.0"  # reachable from the operator's laptop
    assert op.signing.key_file and op.signing.unsigned == "reject"
    assert console_url(op.url) == f"udpout:127.0.0.1:{url.port}"
    # and the daemon builds it signed (the key from the profile, here a stand-in)
    key = tmp_path / "operator.key"
    key.write_bytes(bytes(range(32)))
    os.chmod(key, 0o600)
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    app = build(
        load_profile(
            HARDWARE,
            {
                "autopilot": {"url": "udpin:127.0.0.1:0", "signing": {"key_file": str(key)}},
                "operator": {"url": "udpin:127.0.0.1:0", "signing": {"key_file": str(key)}},
            },
        )
    )
    assert app.operator is not None and app.operator.codec.signing is not None
    assert app.operator.config.signing_state_file == str(tmp_path / "operator_signing_state.json")


def test_the_autopilot_link_is_built_with_its_target_component_and_signing_state(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from flightd.app import link_config

    key = tmp_path / "autopilot.key"
    key.write_bytes(bytes(range(32)))
    os.chmod(key, 0o600)
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    p = load(Profile, {"autopilot": {"target_component": 1, "signing": {"key_file": str(key)}}})
    cfg = link_config(p)
    assert cfg.target_component == 1  # only the flight controller, not a gimbal or camera on sysid 1
    assert cfg.signing_state_file == str(tmp_path / "autopilot_signing_state.json")
    assert link_config(Profile()).signing_state_file is None  # no signing, nothing to keep
