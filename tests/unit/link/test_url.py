"""parse_url: every scheme, its defaults, and errors that name the URL and what is allowed."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from flightd.link.url import LinkUrl, Scheme, UrlError, parse_url

ALLOWED_SCHEMES = "udpin:, udpout:, tcp:, tcpin:, serial:"


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:127.0.0.1:14540", LinkUrl(Scheme.UDPIN, host="127.0.0.1", port=14540)),
        ("udpout:192.168.1.10:14550", LinkUrl(Scheme.UDPOUT, host="192.168.1.10", port=14550)),
        ("tcp:127.0.0.1:5760", LinkUrl(Scheme.TCP, host="127.0.0.1", port=5760)),
        ("tcpin:127.0.0.1:5761", LinkUrl(Scheme.TCPIN, host="127.0.0.1", port=5761)),
        ("serial:/dev/ttyTHS1:921600", LinkUrl(Scheme.SERIAL, device="/dev/ttyTHS1", baud=921600)),
        ("serial:COM3:57600", LinkUrl(Scheme.SERIAL, device="COM3", baud=57600)),
        # mavutil also accepts the scheme://host:port spelling and upper-case schemes.
        ("udpin://127.0.0.1:14540", LinkUrl(Scheme.UDPIN, host="127.0.0.1", port=14540)),
        ("TCP:localhost:5760", LinkUrl(Scheme.TCP, host="localhost", port=5760)),
        # A device path that itself contains a colon keeps everything left of the last one.
        (
            "serial:/dev/serial/by-id/usb-a:b:115200",
            LinkUrl(Scheme.SERIAL, device="/dev/serial/by-id/usb-a:b", baud=115200),
        ),
    ],
)
def test_every_scheme_parses(url: str, expected: LinkUrl) -> None:
    assert parse_url(url) == expected


@pytest.mark.parametrize(
    ("url", "host"),
    [
        ("udpin::14540", "0.0.0.0"),  # listening links listen everywhere by default
        ("tcpin::5760", "0.0.0.0"),
        ("udpout::14550", "127.0.0.1"),  # outgoing links default to this machine
        ("tcp::5760", "127.0.0.1"),
    ],
)
def test_empty_host_defaults_by_direction(url: str, host: str) -> None:
    assert parse_url(url).host == host


@pytest.mark.parametrize("url", ["udpin:127.0.0.1:0", "tcpin:127.0.0.1:0"])
def test_port_zero_allowed_for_listeners(url: str) -> None:
    # Given a listening link on port 0, the kernel picks the port when it binds.
    assert parse_url(url).port == 0


def test_is_datagram_only_for_udp() -> None:
    assert {s for s in Scheme if parse_url(_sample(s)).is_datagram} == {Scheme.UDPIN, Scheme.UDPOUT}


def _sample(s: Scheme) -> str:
    return "serial:/dev/ttyUSB0:57600" if s is Scheme.SERIAL else f"{s.value}:127.0.0.1:14540"


@pytest.mark.parametrize(
    ("url", "match"),
    [
        (
            "",
            r"connection URL '' must look like udpin:127\.0\.0\.1:14540 \(schemes " + ALLOWED_SCHEMES + r"\)",
        ),
        ("localhost", r"connection URL 'localhost' must look like .*schemes " + ALLOWED_SCHEMES),
        (
            "http:example.com:80",
            r"connection URL 'http:example.com:80': unknown scheme 'http', expected one of "
            + ALLOWED_SCHEMES,
        ),
        ("udp:127.0.0.1:14540", r"unknown scheme 'udp', expected one of " + ALLOWED_SCHEMES),
        ("udpin:14540", r"connection URL 'udpin:14540': expected udpin:HOST:PORT"),
        ("tcp:localhost", r"connection URL 'tcp:localhost': expected tcp:HOST:PORT"),
        ("serial:/dev/ttyUSB0", r"connection URL 'serial:/dev/ttyUSB0': expected serial:DEVICE:BAUD"),
        (
            "udpin:127.0.0.1:port",
            r"connection URL 'udpin:127.0.0.1:port': port 'port' is not a number"
            r" \(expected udpin:HOST:PORT\)",
        ),
        (
            "serial:/dev/ttyUSB0:fast",
            r"connection URL 'serial:/dev/ttyUSB0:fast': baud 'fast' is not a number"
            r" \(expected serial:DEVICE:BAUD\)",
        ),
        ("udpin:127.0.0.1:65536", r"connection URL 'udpin:127.0.0.1:65536': port 65536 outside \[0, 65535\]"),
        ("tcp:127.0.0.1:-1", r"port -1 outside \[0, 65535\]"),
        (
            "udpout:127.0.0.1:0",
            r"connection URL 'udpout:127.0.0.1:0': port 0 is only meaningful for listening",
        ),
        ("tcp:127.0.0.1:0", r"port 0 is only meaningful for listening links"),
        (
            "serial:/dev/ttyUSB0:299",
            r"connection URL 'serial:/dev/ttyUSB0:299': baud 299 outside \[300, 12000000\]",
        ),
        ("serial:/dev/ttyUSB0:12000001", r"baud 12000001 outside \[300, 12000000\]"),
        (
            "serial::57600",
            r"connection URL 'serial::57600': empty serial device \(expected serial:DEVICE:BAUD\)",
        ),
    ],
)
def test_errors_name_the_url_and_what_is_allowed(url: str, match: str) -> None:
    with pytest.raises(UrlError, match=match):
        parse_url(url)


def test_non_string_is_refused() -> None:
    with pytest.raises(UrlError, match=r"connection URL 14540 must look like"):
        parse_url(14540)  # type: ignore[arg-type]


def test_url_error_is_a_value_error() -> None:
    # Config loading catches ValueError; a bad URL in a profile must be caught there too.
    assert issubclass(UrlError, ValueError)


_hosts = st.sampled_from(["127.0.0.1", "0.0.0.0", "10.0.0.2", "localhost", "fcu.local"])


@given(
    scheme=st.sampled_from([Scheme.UDPIN, Scheme.UDPOUT, Scheme.TCP, Scheme.TCPIN]),
    host=_hosts,
    port=st.integers(1, 65535),
)
def test_network_url_round_trips_through_str(scheme: Scheme, host: str, port: int) -> None:
    # Given any valid network URL, str() gives back a URL that parses to the same thing.
    url = parse_url(f"{scheme.value}:{host}:{port}")
    assert (url.host, url.port, url.scheme) == (host, port, scheme)
    assert parse_url(str(url)) == url


@given(device=st.sampled_from(["/dev/ttyTHS1", "/dev/ttyACM0", "COM7"]), baud=st.integers(300, 12_000_000))
def test_serial_url_round_trips_through_str(device: str, baud: int) -> None:
    url = parse_url(f"serial:{device}:{baud}")
    assert (url.device, url.baud) == (device, baud)
    assert parse_url(str(url)) == url
