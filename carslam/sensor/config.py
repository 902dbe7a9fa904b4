"""``[can]``: the CAN gateway's configuration (bus, receive buffer, scans, tick clock, recording).

Built and validated by :func:`carslam.config.build`; every field carries its range and its
documentation (``carslam config check`` and docs/configuration.md show them).  The defaults are
the car's: SocketCAN ``can0`` at 500 kbit/s, the RPLIDAR A1 mounted 0.10 m ahead of the rear
axle (docs/reference-car.md), 11-bit STM32 tick (docs/protocol.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from carslam import reference_car as car
from carslam.config import setting
from carslam.errors import ConfigError

#: python-can interfaces carslam knows to work (others may, but are not tested)
INTERFACES: tuple[str, ...] = ("socketcan", "virtual", "slcan", "pcan", "kvaser", "vector")


@dataclass(frozen=True)
class CanConfig:
    """How the host talks to the STM32 and how it interprets what it hears."""

    interface: str = setting(
        "socketcan", choices=INTERFACES, doc="python-can interface (socketcan on the car)"
    )
    channel: str = setting("can0", doc="CAN channel: can0 on the car, vcan0 / any name in tests")
    bitrate: int = setting(
        500_000,
        choices=(125_000, 250_000, 500_000, 1_000_000),
        doc="bit rate in bit/s (socketcan: set by `ip link`, informative only)",
    )
    receive_buffer_bytes: int = setting(
        1_048_576,
        min=0,
        max=64 * 1024 * 1024,
        doc="SO_RCVBUF of the SocketCAN socket (0 = kernel default, ~278 frames); "
        "the kernel caps it at net.core.rmem_max",
    )
    listen_only: bool = setting(
        False, doc="never transmit (passive monitoring; replay forces this on)"
    )
    min_scan_fraction: float = setting(
        0.5,
        min=0.0,
        max=1.0,
        doc="a scan is dropped when fewer than this fraction of its bins arrived",
    )
    lidar_mount_x_m: float = setting(
        car.LIDAR_MOUNT[0], min=-2.0, max=2.0, doc="lidar x in the base (rear-axle) frame, m"
    )
    lidar_mount_y_m: float = setting(
        car.LIDAR_MOUNT[1], min=-2.0, max=2.0, doc="lidar y in the base frame, m"
    )
    lidar_mount_yaw_rad: float = setting(
        car.LIDAR_MOUNT[2],
        min=-3.15,
        max=3.15,
        doc="lidar yaw in the base frame, rad (CCW positive)",
    )
    range_min_m: float = setting(0.15, min=0.0, max=5.0, doc="shortest valid lidar range, m")
    range_max_m: float = setting(12.0, min=0.5, max=100.0, doc="longest valid lidar range, m")
    instantaneous_scan: bool = setting(
        True,
        doc="treat all bins of a revolution as taken at the header tick (bin_dt_s = 0); "
        "false = bin k at tick + k * period / n_bins",
    )
    clock_window_s: float = setting(
        5.0,
        min=0.2,
        max=120.0,
        doc="tick clock: the host-minus-STM32 offset is the minimum over this window",
    )
    clock_resync_s: float = setting(
        0.25,
        min=0.005,
        max=1.0,
        doc="tick clock: frames consistently this much later (or any earlier) than the "
        "offset estimate mean the STM32 clock restarted: resynchronise",
    )
    clock_resync_hold_s: float = setting(
        0.5,
        min=0.0,
        max=10.0,
        doc="tick clock: how long frames must stay late before resynchronising "
        "(a receive burst is shorter)",
    )
    record_path: str = setting(
        "",
        doc="candump -l recording of the bus (e.g. /var/lib/carslam/bus.log; "
        "relative = inside the state directory); empty = off",
    )
    record_max_bytes: int = setting(
        50_000_000, min=10_000, max=10**11, doc="rotate the recording at this size"
    )
    send_timeout_s: float = setting(
        0.005, min=0.0, max=0.1, doc="python-can send timeout; a failed send is counted"
    )

    def __post_init__(self) -> None:
        if self.range_max_m <= self.range_min_m:
            raise ConfigError(
                f"can.range_max_m ({self.range_max_m}) must exceed "
                f"can.range_min_m ({self.range_min_m})"
            )

    @property
    def lidar_mount(self) -> tuple[float, float, float]:
        """(x_m, y_m, yaw_rad) of the lidar in the base frame."""
        return (self.lidar_mount_x_m, self.lidar_mount_y_m, self.lidar_mount_yaw_rad)

    def record_file(self, state_dir: Path) -> Path | None:
        """Absolute recording path (relative paths live in ``state_dir``) or None when off."""
        if not self.record_path:
            return None
        p = Path(self.record_path)
        return p if p.is_absolute() else state_dir / p
