import pytest

from adapters.urls import LinkUrl, default_url, parse_url


@pytest.mark.parametrize(
    "text, kind, host, port, pym, sdk",
    [
        ("udpin:127.0.0.1:14540", "udpin", "127.0.0.1", 14540, "udpin:127.0.0.1:14540", "udpin://127.0.0.1:14540"),
        ("udpin://0.0.0.0:14541", "udpin", "0.0.0.0", 14541, "udpin:0.0.0.0:14541", "udpin://0.0.0.0:14541"),
        ("udp:127.0.0.1:14550", "udpin", "127.0.0.1", 14550, "udpin:127.0.0.1:14550", "udpin://127.0.0.1:14550"),
        ("udpout:10.0.0.2:14555", "udpout", "10.0.0.2", 14555, "udpout:10.0.0.2:14555", "udpout://10.0.0.2:14555"),
        ("tcp:127.0.0.1:5770", "tcp", "127.0.0.1", 5770, "tcp:127.0.0.1:5770", "tcpout://127.0.0.1:5770"),
        ("tcp://127.0.0.1:5760", "tcp", "127.0.0.1", 5760, "tcp:127.0.0.1:5760", "tcpout://127.0.0.1:5760"),
    ],
)
def test_network_urls(text, kind, host, port, pym, sdk):
    u = parse_url(text)
    assert (u.kind, u.host, u.port) == (kind, host, port)
    assert u.pymavlink() == pym
    assert u.mavsdk() == sdk
    assert parse_url(str(u)) == u  # round trip


@pytest.mark.parametrize(
    "text, device, baud",
    [("serial:/dev/ttyUSB0:921600", "/dev/ttyUSB0", 921600), ("serial:///dev/ttyACM0", "/dev/ttyACM0", 57600),
     ("/dev/ttyAMA0:115200", "/dev/ttyAMA0", 115200), ("COM3", "COM3", 57600)],
)
def test_serial_urls(text, device, baud):
    u = parse_url(text)
    assert (u.kind, u.device, u.baud) == ("serial", device, baud)
    assert u.mavsdk() == f"serial://{device}:{baud}"
    assert u.pymavlink() == device


@pytest.mark.parametrize("bad", ["", "udpin:127.0.0.1", "http://x:1", "tcp::5760", "udpin:1.2.3.4:70000", "14540"])
def test_bad_urls_name_the_forms(bad):
    with pytest.raises(ValueError, match="udpin:HOST:PORT|out of range|needs a host"):
        parse_url(bad)


def test_default_url_follows_px4_sitl():
    assert default_url("127.0.0.1", 14540, 3) == LinkUrl("udpin", "127.0.0.1", 14543)
