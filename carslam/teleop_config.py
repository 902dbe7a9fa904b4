"""``[teleop]``'s settings (:class:`TeleopConfig`), apart from :mod:`carslam.teleop`.

Reading a config file imports every section's class; this module imports nothing of the CAN
protocol (python-can, cantools and the DBC), so ``carslam map --config FILE`` and
``carslam config check`` do not pay for them.
"""

from __future__ import annotations

from dataclasses import dataclass

from carslam.config import setting


@dataclass(frozen=True)
class TeleopConfig:
    """``[teleop]``: driving the car from a client."""

    enabled: bool = setting(True, doc="accept teleop commands from clients at all")
    drive_period_s: float = setting(
        0.02, min=0.005, max=0.1, doc="DRIVE_CMD period (the firmware's deadman is 200 ms)"
    )
    deadman_s: float = setting(
        0.25,
        min=0.02,
        max=2.0,
        doc="no fresh client command for this long -> throttle 0, enable 0",
    )
    max_rx_lag_s: float = setting(
        0.15,
        min=0.0,
        max=10.0,
        doc="while the daemon reads the bus (SocketCAN) this much later than frames arrive, it"
        " sends enable 0: it would see an STM32 reset that late (0 = off)",
    )
    rise_max_status_gap_s: float = setting(
        0.5,
        min=0.15,
        max=5.0,
        doc="a rise of enable (0 -> 1) waits for an STM32_STATUS stamped after the last"
        " DRIVE_CMD; none within this long, or a gap this long in the STATUS stream before"
        " it, refuses the rise (re-arm required)",
    )
    aux_period_s: float = setting(
        0.5, min=0.05, max=5.0, doc="AUX_CMD is repeated at least this often"
    )
    heartbeat_period_s: float = setting(
        0.1, min=0.02, max=1.0, doc="HOST_HEARTBEAT period (10 Hz in the contract)"
    )
    max_throttle_pct: int = setting(
        60, min=0, max=100, doc="client throttle is clamped to +- this (percent)"
    )
    max_steering_pct: int = setting(
        100, min=0, max=100, doc="client steering is clamped to +- this (percent)"
    )
    estop_release_keys: tuple[str, ...] = setting(
        [],
        doc="clients (Z85 CURVE public keys) that may release anyone's e-stop, besides the"
        " client that pressed it",
    )
