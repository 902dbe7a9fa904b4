"""From decoded STM32 frames to host-time-stamped samples: odometry, laser scans, STM32 state.

:class:`CanSource` sits right after :class:`firmware_protocol.receiver.FrameReceiver` (which
decodes, checks E2E and reassembles scans) and turns its events into what the rest of carslam
uses:

- ``ODOMETRY`` -> :class:`OdometrySample`: the host time of the sample (via :class:`TickClock`),
  the raw gyro rate in rad/s (no bias removed: that is the odometry fusion's job), the
  firmware's wheel speed, the *unwrapped* Hall pulse deltas since the previous sample (the
  counters wrap at 256 and restart at an STM32 reset), the reverse bit, and the STM32-clock
  ``dt_s`` since the previous sample (immune to receive jitter).
- a reassembled scan -> :class:`carslam.sensor.types.LaserScan`: bins with range 0 are
  ``NO_RETURN`` (the lidar looked and saw nothing in 0.15..12 m), bins of lost segments are
  ``MISSING`` (no data), bins shorter than ``range_min_m`` are ``MISSING`` too (a reading the
  lidar cannot make), bins beyond ``range_max_m`` are ``NO_RETURN``; bin k at angle
  ``k * 2 pi / n_bins`` counter-clockwise; the mount pose from the config.
- ``STM32_STATUS`` -> the STM32's state (BOOT / IDLE / DRIVING / FAILSAFE / FAULT), fault flags,
  battery and temperature.  A BOOT after any other state, or the first BOOT seen, means the
  STM32 restarted: tick clock and pulse counters are resynchronised and the daemon keeps going.

The 11-bit tick mapping is described in :class:`TickClock`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from carslam.sensor.config import CanConfig
from carslam.sensor.types import BinStatus, LaserScan

WRAP_MS = 2048
PULSE_WRAP = 256
GYRO_LSB_PER_DPS = 131.0


class TickTime(NamedTuple):
    """A tick placed on both clocks."""

    stm_s: float  #: unwrapped STM32 time since this epoch's reference, s
    host_s: float  #: the same instant on the host clock, s
    epoch: int  #: increases at every resynchronisation


class TickClock:
    """Robust 11-bit tick -> host time mapping.

    The STM32 stamps ODOMETRY and LIDAR_SCAN_HEADER with ``tick_ms`` (11 bits: it wraps every
    2.048 s).  The host stamps every frame when it arrives: the sampling instant plus a latency
    that is never negative but varies (bus arbitration, the socket queue, the event loop, bursts
    after a stall).  The lower-envelope filter of one-way clock synchronisation (Moon, Skelly &
    Towsley, "Estimation and removal of clock skew from network delay measurements", INFOCOM
    1999) keeps the *smallest* ``host - stm32`` offset seen over a sliding window: the frames
    that travelled fastest define the relation, late ones cannot pull it.

    Unwrapping uses the host clock rather than the previous tick: the wrap count ``k`` is the
    one whose ``tick / 1000 + 2.048 k`` lies closest to ``host_rx - offset``.  This survives gaps
    of any length (lidar stall, heavy frame loss, reordering) as long as one frame's excess
    latency stays under half a wrap (1.024 s).

    A restarted STM32 starts its tick from 0.  The owner calls :meth:`reset` when it learns of it
    (STATUS = BOOT); independently, frames that arrive *before* they could have been sent (the
    offset drops by more than ``resync_s``) or stay later than ``resync_s`` for
    ``resync_hold_s`` make the clock resynchronise on its own.  Each new relation starts a new
    ``epoch``: STM32 times of different epochs cannot be subtracted.
    """

    def __init__(
        self,
        *,
        window_s: float = 5.0,
        resync_s: float = 0.25,
        resync_hold_s: float = 0.5,
        wrap_ms: int = WRAP_MS,
    ) -> None:
        if window_s <= 0 or resync_s <= 0 or resync_hold_s < 0:
            raise ValueError("window_s and resync_s must be > 0, resync_hold_s >= 0")
        self.window_s = float(window_s)
        self.resync_s = float(resync_s)
        self.resync_hold_s = float(resync_hold_s)
        self.wrap_s = wrap_ms / 1000.0
        self._wrap_ms = int(wrap_ms)
        self._offset_s: float | None = None
        # monotonic min-queue of (host_rx_s, offset_s): offsets strictly increase front to back
        self._window: deque[tuple[float, float]] = deque()
        self._late_since_s: float | None = None
        self._started = False
        self.epoch = 0
        self.resyncs = 0  #: resynchronisations decided by the clock itself
        self.resets = 0  #: resets requested by the owner
        self.late_frames = 0  #: frames that arrived later than resync_s (bursts)

    @property
    def synced(self) -> bool:
        return self._offset_s is not None

    @property
    def offset_s(self) -> float | None:
        """Current host-minus-STM32 offset estimate (None before the first observation)."""
        return self._offset_s

    def reset(self) -> None:
        """The STM32 restarted: forget the relation; the next observation starts a new epoch."""
        self._clear()
        self.resets += 1

    def _clear(self) -> None:
        self._offset_s = None
        self._window.clear()
        self._late_since_s = None

    def _unwrap(self, tick_ms: int, host_rx_s: float, offset_s: float) -> float:
        base = (int(tick_ms) % self._wrap_ms) / 1000.0
        k = round((host_rx_s - offset_s - base) / self.wrap_s)
        return base + k * self.wrap_s

    def _start(self, tick_ms: int, host_rx_s: float) -> TickTime:
        if self._started:
            self.epoch += 1
        self._started = True
        stm_s = (int(tick_ms) % self._wrap_ms) / 1000.0
        off = host_rx_s - stm_s
        self._offset_s = off
        self._window.clear()
        self._window.append((host_rx_s, off))
        self._late_since_s = None
        return TickTime(stm_s, stm_s + off, self.epoch)

    def observe(self, tick_ms: int, host_rx_s: float) -> TickTime:
        """Place a periodic sample's tick (ODOMETRY) and let it refine the offset."""
        if self._offset_s is None:
            return self._start(tick_ms, host_rx_s)
        stm_s = self._unwrap(tick_ms, host_rx_s, self._offset_s)
        off = host_rx_s - stm_s
        excess_s = off - self._offset_s
        if excess_s < -self.resync_s:
            # arrived long before it could have been sent: the tick restarted
            self.resyncs += 1
            self._clear()
            return self._start(tick_ms, host_rx_s)
        if excess_s > self.resync_s:
            self.late_frames += 1
            if self._late_since_s is None:
                self._late_since_s = host_rx_s
            if host_rx_s - self._late_since_s >= self.resync_hold_s:
                self.resyncs += 1
                self._clear()
                return self._start(tick_ms, host_rx_s)
            # a burst: the frame was delayed, do not let it move the estimate
            return TickTime(stm_s, stm_s + self._offset_s, self.epoch)
        self._late_since_s = None
        window = self._window
        while window and window[-1][1] >= off:
            window.pop()
        window.append((host_rx_s, off))
        while window[0][0] < host_rx_s - self.window_s:
            window.popleft()
        self._offset_s = window[0][1]
        return TickTime(stm_s, stm_s + self._offset_s, self.epoch)

    def convert(self, tick_ms: int, host_rx_s: float) -> TickTime:
        """Place a tick without refining the offset (a scan header: its frame may be late)."""
        if self._offset_s is None:
            return self._start(tick_ms, host_rx_s)
        stm_s = self._unwrap(tick_ms, host_rx_s, self._offset_s)
        return TickTime(stm_s, stm_s + self._offset_s, self.epoch)


@dataclass(frozen=True)
class OdometrySample:
    """One ODOMETRY frame on the host clock (raw values in SI units, nothing fused yet)."""

    t_s: float  #: host time of the sample
    stm_s: float  #: STM32 time of the sample (unwrapped, within ``epoch``)
    dt_s: float  #: STM32-clock time since the previous sample of the same epoch (0 = first)
    gyro_z_rad_s: float  #: raw yaw rate, CCW positive, bias NOT removed
    wheel_speed_m_s: float  #: firmware speed estimate (no sign), m/s
    pulses_left_delta: int  #: Hall pulses of the left rear wheel since the previous sample
    pulses_right_delta: int  #: same for the right rear wheel
    reverse: bool  #: the motor is commanded in reverse
    epoch: int = 0  #: STM32 clock epoch (changes at a reset)


@dataclass
class Stm32Info:
    """The STM32 as the host last heard it."""

    state: int | None = None  #: Stm32State value (0 BOOT .. 4 FAULT); None before any STATUS
    state_name: str = "UNKNOWN"
    fault_flags: int = 0
    fault_names: tuple[str, ...] = ()
    battery_mv: int = 0
    imu_temp_degc: int = 0
    protocol_version: int = 0
    last_status_s: float | None = None  #: host time of the last STATUS
    resets: int = 0  #: restarts seen (BOOT after another state, or first BOOT seen)

    def as_dict(self) -> dict[str, Any]:
        return {
            "state": self.state_name,
            "fault_flags": self.fault_flags,
            "faults": list(self.fault_names),
            "battery_mv": self.battery_mv,
            "imu_temp_degc": self.imu_temp_degc,
            "protocol_version": self.protocol_version,
            "resets": self.resets,
        }


STATE_NAMES = {0: "BOOT", 1: "IDLE", 2: "DRIVING", 3: "FAILSAFE", 4: "FAULT"}
FAULT_NAMES = (
    "imu_fault",
    "lidar_fault",
    "encoder_fault",
    "cmd_timeout",
    "low_voltage",
    "can_error_passive",
    "watchdog_reset",
)


@dataclass
class SourceCounters:
    odometry_samples: int = 0
    odometry_out_of_order: int = 0  #: STM32 time not after the previous sample: dropped
    pulse_resets: int = 0  #: pulse counters restarted (reset)
    scans: int = 0
    scans_before_sync: int = 0  #: scans before any odometry placed the clock (kept)
    status_frames: int = 0
    clock_resyncs: int = 0
    bins_hit: int = 0
    bins_no_return: int = 0
    bins_missing: int = 0
    bins_out_of_range: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class _PulseState:
    left: int | None = None
    right: int | None = None


@dataclass
class CanSource:
    """Decoded frames -> host-time samples (see the module docstring).

    The caller passes each event with its host receive time; nothing here reads a clock.
    """

    config: CanConfig
    clock: TickClock = field(init=False)
    stm32: Stm32Info = field(default_factory=Stm32Info)
    counters: SourceCounters = field(default_factory=SourceCounters)

    def __post_init__(self) -> None:
        cfg = self.config
        self.clock = TickClock(
            window_s=cfg.clock_window_s,
            resync_s=cfg.clock_resync_s,
            resync_hold_s=cfg.clock_resync_hold_s,
        )
        self._pulses = _PulseState()
        self._last_stm_s: float | None = None
        self._last_epoch = -1
        self._last_t_s = -math.inf
        self._scan_index = 0

    # -- STM32 restarts ---------------------------------------------------------------------
    def stm32_reset(self) -> None:
        """The STM32 restarted: resynchronise the tick and the pulse counters."""
        self.clock.reset()
        self._pulses = _PulseState()
        self._last_stm_s = None
        self.counters.pulse_resets += 1

    # -- ODOMETRY ---------------------------------------------------------------------------
    def odometry(
        self,
        *,
        tick_ms: int,
        gyro_z_lsb: int,
        wheel_speed_cm_s: int,
        pulses_left: int,
        pulses_right: int,
        reverse: bool,
        host_rx_s: float,
    ) -> OdometrySample | None:
        """One ODOMETRY frame's raw fields -> a sample (None: out of order, dropped)."""
        resyncs_before = self.clock.resyncs
        tt = self.clock.observe(tick_ms, host_rx_s)
        if self.clock.resyncs != resyncs_before:
            # the clock found a restart on its own: pulse counters restarted as well
            self.counters.clock_resyncs += 1
            self._pulses = _PulseState()
            self._last_stm_s = None
        if tt.epoch != self._last_epoch:
            self._last_stm_s = None
            self._last_epoch = tt.epoch
        if self._last_stm_s is not None and tt.stm_s <= self._last_stm_s:
            self.counters.odometry_out_of_order += 1
            return None
        dt_s = 0.0 if self._last_stm_s is None else tt.stm_s - self._last_stm_s
        self._last_stm_s = tt.stm_s
        dl, dr = self._pulse_deltas(int(pulses_left), int(pulses_right))
        t_s = max(tt.host_s, self._last_t_s)  # never let host time run backwards
        self._last_t_s = t_s
        self.counters.odometry_samples += 1
        return OdometrySample(
            t_s=t_s,
            stm_s=tt.stm_s,
            dt_s=dt_s,
            gyro_z_rad_s=math.radians(gyro_z_lsb / GYRO_LSB_PER_DPS),
            wheel_speed_m_s=wheel_speed_cm_s / 100.0,
            pulses_left_delta=dl,
            pulses_right_delta=dr,
            reverse=bool(reverse),
            epoch=tt.epoch,
        )

    def _pulse_deltas(self, left: int, right: int) -> tuple[int, int]:
        p = self._pulses
        if p.left is None or p.right is None:
            dl = dr = 0
        else:
            dl = (left - p.left) % PULSE_WRAP
            dr = (right - p.right) % PULSE_WRAP
        p.left, p.right = left, right
        return dl, dr

    # -- STM32_STATUS -----------------------------------------------------------------------
    def status(
        self,
        *,
        state: int,
        fault_flags: int,
        battery_mv: int,
        imu_temp_degc: int,
        protocol_version: int,
        host_rx_s: float,
    ) -> bool:
        """Update the STM32 state; return True when this STATUS reveals a restart."""
        info = self.stm32
        self.counters.status_frames += 1
        restarted = int(state) == 0 and info.state != 0
        info.state = int(state)
        info.state_name = STATE_NAMES.get(int(state), f"STATE_{int(state)}")
        info.fault_flags = int(fault_flags)
        info.fault_names = tuple(n for i, n in enumerate(FAULT_NAMES) if fault_flags >> i & 1)
        info.battery_mv = int(battery_mv)
        info.imu_temp_degc = int(imu_temp_degc)
        info.protocol_version = int(protocol_version)
        info.last_status_s = host_rx_s
        if restarted:
            info.resets += 1
            self.stm32_reset()
        return restarted

    # -- scans ------------------------------------------------------------------------------
    def scan(
        self,
        *,
        scan_id: int,
        tick_ms: int,
        period_s: float,
        ranges_mm: np.ndarray,
        missing: np.ndarray,
        complete: bool,
        host_rx_s: float,
    ) -> LaserScan:
        """A reassembled revolution -> LaserScan on the host clock."""
        cfg = self.config
        if not self.clock.synced:
            self.counters.scans_before_sync += 1
        # the header's tick: the scan is delivered after its last segment, so do not let its
        # receive time refine the offset
        tt = self.clock.convert(tick_ms, host_rx_s)
        ranges_m = np.asarray(ranges_mm, dtype=np.float64) / 1000.0
        miss = np.asarray(missing, dtype=bool)
        n = int(ranges_m.shape[0])
        status = np.full(n, BinStatus.HIT, dtype=np.uint8)
        zero = ranges_m <= 0.0
        too_short = ~zero & (ranges_m < cfg.range_min_m)
        too_long = ~zero & (ranges_m > cfg.range_max_m)
        status[zero | too_long] = BinStatus.NO_RETURN
        status[too_short] = BinStatus.MISSING
        status[miss] = BinStatus.MISSING
        ranges_m[status != BinStatus.HIT] = 0.0
        c = self.counters
        c.scans += 1
        c.bins_hit += int(np.count_nonzero(status == BinStatus.HIT))
        c.bins_no_return += int(np.count_nonzero(status == BinStatus.NO_RETURN))
        c.bins_missing += int(np.count_nonzero(miss))
        c.bins_out_of_range += int(np.count_nonzero((too_short | too_long) & ~miss))
        index = self._scan_index
        self._scan_index += 1
        return LaserScan(
            t_s=tt.host_s,
            ranges_m=ranges_m,
            status=status,
            angle_min_rad=0.0,
            angle_increment_rad=2.0 * math.pi / max(n, 1),
            range_min_m=cfg.range_min_m,
            range_max_m=cfg.range_max_m,
            mount=cfg.lidar_mount,
            bin_dt_s=0.0 if cfg.instantaneous_scan else period_s / max(n, 1),
            scan_id=int(scan_id),
            source_index=index,
            meta={
                "complete": 1.0 if complete else 0.0,
                "period_s": float(period_s),
                "missing_bins": float(np.count_nonzero(miss)),
                "stm_s": tt.stm_s,
                "epoch": float(tt.epoch),
            },
        )
