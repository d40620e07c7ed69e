"""`fesexo rig list`: the CAN adapters and serial ports a lab plugs in, with the protocol keys that
choose them and a USB serial latency timer that is too slow for the 25 ms FES update."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.hardware import discover


def _ports(*devices: tuple[str, str, str]) -> list[SimpleNamespace]:
    return [SimpleNamespace(device=d, description=desc, hwid=hwid) for d, desc, hwid in devices]


@pytest.fixture
def lab(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """A machine with a SocketCAN adapter, an FTDI adapter at the default 16 ms and one at 1 ms."""
    sysfs = tmp_path / "usb-serial"
    for name, timer in (("ttyUSB0", "16"), ("ttyUSB1", "1")):
        (sysfs / name).mkdir(parents=True)
        (sysfs / name / "latency_timer").write_text(f"{timer}\n", encoding="ascii")
    monkeypatch.setattr(discover, "USB_SERIAL_SYSFS", sysfs)
    monkeypatch.setattr(
        discover.list_ports,
        "comports",
        lambda: _ports(
            ("/dev/ttyUSB1", "FT232R USB UART", "USB VID:PID=0403:6001 SER=B"),
            ("/dev/ttyUSB0", "FT232R USB UART", "USB VID:PID=0403:6001 SER=A"),
            ("/dev/ttyS0", "", ""),
        ),
    )
    asked: list[list[str]] = []

    def detect(interfaces: list[str]) -> list[dict[str, str]]:
        asked.append(interfaces)
        return [{"interface": "socketcan", "channel": "can0"}, {"interface": "socketcan", "channel": "can0"}]

    monkeypatch.setattr(discover.can, "detect_available_configs", detect)
    return sysfs


def test_the_latency_timer_of_a_usb_serial_adapter_is_read_and_too_slow_ones_are_flagged(lab: Path) -> None:
    ports = {p.device: p for p in discover.serial_ports(lab)}
    assert list(ports) == ["/dev/ttyS0", "/dev/ttyUSB0", "/dev/ttyUSB1"]
    assert ports["/dev/ttyUSB0"].latency_timer_ms == 16
    fix = ports["/dev/ttyUSB0"].latency_fix
    assert fix is not None and f"sudo tee {lab / 'ttyUSB0' / 'latency_timer'}" in fix
    assert ports["/dev/ttyUSB1"].latency_fix is None  # 1 ms is what the FES update needs
    assert ports["/dev/ttyS0"].latency_timer_ms is None and ports["/dev/ttyS0"].description == "n/a"


def test_can_detection_asks_only_for_real_adapters_and_lists_each_channel_once(lab: Path) -> None:
    (channel,) = discover.can_channels()
    assert channel.protocol_keys == '[rig.exo] interface = "socketcan", channel = "can0"'
    assert (
        "virtual" not in discover.CAN_HARDWARE_INTERFACES
        and "udp_multicast" not in discover.CAN_HARDWARE_INTERFACES
    )


def test_rig_list_shows_the_keys_to_set_and_how_to_lower_a_latency_timer(lab: Path) -> None:
    done = CliRunner().invoke(app, ["rig", "list"], env={"COLUMNS": "250"})
    assert done.exit_code == 0, done.output
    out = done.output
    assert 'interface = "socketcan", channel = "can0"' in out
    assert '[rig.stimulator] port = "/dev/ttyUSB0"' in out
    assert "latency timer 16 ms" in out and "echo 1 | sudo tee" in out
    assert 'kind = "hardware"' in out
