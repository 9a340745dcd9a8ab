"""signing.load_key: the three key-file spellings, the permission check and missing files."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest

from flightd.link.signing import SIGNING_EPOCH_UNIX_S, SigningError, load_key, signing_timestamp_now

KEY = bytes(range(0x80, 0xA0))  # 32 bytes, not valid UTF-8 text


def _write(tmp_path: Path, content: bytes, mode: int = 0o600, name: str = "key") -> Path:
    p = tmp_path / name
    p.write_bytes(content)
    os.chmod(p, mode)
    return p


def test_raw_32_bytes_are_the_key(tmp_path: Path) -> None:
    assert load_key(_write(tmp_path, KEY)) == KEY


@pytest.mark.parametrize("spelling", [KEY.hex(), KEY.hex().upper(), "  " + KEY.hex() + "\n"])
def test_64_hex_characters_are_the_key(tmp_path: Path, spelling: str) -> None:
    assert load_key(_write(tmp_path, spelling.encode())) == KEY


@pytest.mark.parametrize("content", [b"correct horse battery staple\n", b"hunter2", b"x" * 65])
def test_passphrase_is_hashed_with_sha256(tmp_path: Path, content: bytes) -> None:
    # Given a passphrase (surrounding whitespace is not part of it), the key is SHA-256 of it, as
    # MAVProxy's `signing setup` derives it.
    assert load_key(_write(tmp_path, content)) == hashlib.sha256(content.strip()).digest()


def test_64_characters_that_are_not_hex_are_a_passphrase(tmp_path: Path) -> None:
    text = b"g" * 64
    assert load_key(_write(tmp_path, text)) == hashlib.sha256(text).digest()


def test_every_spelling_gives_32_bytes(tmp_path: Path) -> None:
    for i, content in enumerate([KEY, KEY.hex().encode(), b"pass"]):
        assert len(load_key(_write(tmp_path, content, name=f"k{i}"))) == 32


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o700 | 0o004])
def test_key_readable_by_others_is_refused_with_the_fix(tmp_path: Path, mode: int) -> None:
    p = _write(tmp_path, KEY, mode=mode)
    with pytest.raises(
        SigningError,
        match=rf"signing key {p} is accessible by group/others \(mode {mode:o}\); "
        rf"run: chmod 600 {p}",
    ):
        load_key(p)


def test_mode_0644_message_names_chmod_600(tmp_path: Path) -> None:
    p = _write(tmp_path, KEY, mode=0o644)
    with pytest.raises(SigningError, match="chmod 600"):
        load_key(p)


def test_permission_check_can_be_waived(tmp_path: Path) -> None:
    assert load_key(_write(tmp_path, KEY, mode=0o644), require_private=False) == KEY


@pytest.mark.parametrize("mode", [0o600, 0o400])
def test_owner_only_modes_are_accepted(tmp_path: Path, mode: int) -> None:
    assert load_key(_write(tmp_path, KEY, mode=mode)) == KEY


def test_missing_file_names_the_path(tmp_path: Path) -> None:
    p = tmp_path / "nope.key"
    with pytest.raises(SigningError, match=rf"signing key {p}: No such file or directory"):
        load_key(p)


@pytest.mark.parametrize("content", [b"", b"  \n\t\n"])
def test_empty_key_file_is_refused(tmp_path: Path, content: bytes) -> None:
    p = _write(tmp_path, content)
    with pytest.raises(SigningError, match=rf"signing key {p} is empty"):
        load_key(p)


def test_signing_error_is_a_value_error() -> None:
    assert issubclass(SigningError, ValueError)


def test_signing_timestamp_counts_10us_since_2015(monkeypatch: pytest.MonkeyPatch) -> None:
    # Given the wall clock one second after the signing epoch, the timestamp is 100 000 units.
    monkeypatch.setattr("flightd.link.signing.time.time", lambda: SIGNING_EPOCH_UNIX_S + 1.0)
    assert signing_timestamp_now() == 100_000


def test_a_32_character_passphrase_is_hashed_not_taken_raw(tmp_path):
    # Given a 32-character passphrase saved without a newline (as `echo -n` writes it)
    phrase = b"correct horse battery staple 123"
    assert len(phrase) == 32
    p = tmp_path / "k"
    p.write_bytes(phrase)
    p.chmod(0o600)
    # Then it is derived as MAVProxy derives it, not used as the key bytes themselves
    assert load_key(p) == hashlib.sha256(phrase).digest()
