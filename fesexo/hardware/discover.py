"""Finding the devices of a real rig: the CAN interfaces python-can detects and the serial ports
pyserial lists, with what to set in the protocol and what to fix before a session.

The 25 ms FES update and the RehaStim 2's 100 ms acknowledgement timeout need a USB serial adapter
to pass bytes on at once; a Linux FTDI adapter holds them for its latency timer (16 ms by default),
so one above 1 ms is reported with how to lower it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import can
from serial.tools import list_ports

# python-can's interfaces for real adapters (its virtual and udp_multicast buses are always there)
CAN_HARDWARE_INTERFACES = (
    "socketcan", "pcan", "kvaser", "vector", "ixxat", "gs_usb", "slcan", "nican", "neovi", "cantact",
    "systec", "usb2can", "etas", "nixnet", "canalystii", "seeedstudio", "robotell",
)  # fmt: skip
LATENCY_TIMER_MAX_MS = 1
USB_SERIAL_SYSFS = Path("/sys/bus/usb-serial/devices")


@dataclass(frozen=True)
class CanChannel:
    interface: str
    channel: str

    @property
    def protocol_keys(self) -> str:
        return f'[rig.exo] interface = "{self.interface}", channel = "{self.channel}"'


@dataclass(frozen=True)
class SerialPort:
    device: str
    description: str
    hwid: str
    latency_timer_ms: int | None  # Linux USB serial adapters only

    @property
    def protocol_keys(self) -> str:
        return f'[rig.stimulator] port = "{self.device}"'

    @property
    def latency_fix(self) -> str | None:
        """How to lower a latency timer above 1 ms (None when it is fine or unknown)."""
        if self.latency_timer_ms is None or self.latency_timer_ms <= LATENCY_TIMER_MAX_MS:
            return None
        name = Path(self.device).name
        needs = f"the 25 ms FES update needs ≤ {LATENCY_TIMER_MAX_MS} ms"
        return (
            f"latency timer {self.latency_timer_ms} ms ({needs}): "
            f"echo 1 | sudo tee {USB_SERIAL_SYSFS / name / 'latency_timer'} (or a udev rule to keep it)"
        )


@contextmanager
def _quiet_can_logging() -> Iterator[None]:
    """python-can logs a line for every backend whose library is missing: not the operator's news."""
    logger = logging.getLogger("can")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def can_channels(interfaces: tuple[str, ...] = CAN_HARDWARE_INTERFACES) -> list[CanChannel]:
    """The CAN channels of real adapters python-can detects on this machine."""
    with _quiet_can_logging():
        found = can.detect_available_configs(interfaces=list(interfaces))
    return sorted(
        {CanChannel(str(c["interface"]), str(c["channel"])) for c in found},
        key=lambda c: (c.interface, c.channel),
    )


def latency_timer_ms(device: str, sysfs: Path | None = None) -> int | None:
    """A Linux USB serial adapter's latency timer (ms), or None where it has none."""
    path = (sysfs or USB_SERIAL_SYSFS) / Path(device).name / "latency_timer"
    try:
        return int(path.read_text(encoding="ascii").strip())
    except (OSError, ValueError):
        return None


def serial_ports(sysfs: Path | None = None) -> list[SerialPort]:
    """The serial ports pyserial lists, with their USB description and latency timer."""
    return [
        SerialPort(p.device, p.description or "n/a", p.hwid or "n/a", latency_timer_ms(p.device, sysfs))
        for p in sorted(list_ports.comports(), key=lambda p: p.device)
    ]
