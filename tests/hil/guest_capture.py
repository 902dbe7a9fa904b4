"""``carslam fake-stm32`` on a real SocketCAN bus, captured with can-utils: runs in the UML guest.

The fake STM32 sends for 3 s on ``vcan0`` while two independent can-utils receivers capture it,
the way an engineer would check a bus by hand:

- ``candump -l vcan0``: the candump log file (the format of recorded drives' ``can.log``);
- ``candump vcan0``: candump's screen output, afterwards fed to
  ``python -m cantools decode dbc/carslam.dbc`` (decoded by our DBC).  Decoding after the
  capture, not through a pipe while it runs: the Python decoder is slower than the bus in the
  one-CPU guest, candump then blocks on the full pipe with frames still queued on its socket,
  and stopping it discards them.

Both get an 8 MiB receive buffer (``candump -r``), so a capture starved of CPU for a few seconds
loses nothing (with the default ~278-frame buffer it does, on a loaded machine).

The log is then checked against docs/protocol.md with code written here from the contract (not
the project's codec): message rates, DLC 8 and 11-bit identifiers, the E2E alive counters
(nothing lost between the kernel and candump), CRC-8/SAE-J1850 on every E2E frame, and each
complete lidar revolution's segment count and CRC-16/CCITT-FALSE checksum.  The decoded text
must show the same frames by name.  Not collected on the host; see tests/hil/test_hil_vcan.py.
"""

from __future__ import annotations

import importlib.util
import itertools
import os
import re
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "carslam.dbc"
CHANNEL = os.environ.get("CARSLAM_TEST_CHANNEL", "vcan0")
DURATION_S = 3.0
CAPTURE_RCVBUF_BYTES = 8 * 1024 * 1024
pytestmark = pytest.mark.hil

sys.path.insert(0, str(REPO / "tests" / "stm32"))
from stm32_helpers import wait_for_raw_receivers  # noqa: E402  (the SocketCAN harness's)

if not os.path.exists(f"/sys/class/net/{CHANNEL}") and os.environ.get("CARSLAM_UML_GUEST") != "1":
    pytest.skip(
        f"no {CHANNEL} here: run in a guest, python tools/uml/umlcan.py -- pytest {__file__}",
        allow_module_level=True,
    )

STATUS, ODOMETRY, HEADER, SEGMENT, TRAILER = 0x0A0, 0x100, 0x200, 0x201, 0x202
STM32_IDS = {STATUS, ODOMETRY, HEADER, SEGMENT, TRAILER}
NAMES = {
    STATUS: "STM32_STATUS",
    ODOMETRY: "ODOMETRY",
    HEADER: "LIDAR_SCAN_HEADER",
    SEGMENT: "LIDAR_SEGMENT",
    TRAILER: "LIDAR_SCAN_TRAILER",
}


def crc8_sae_j1850(data: bytes) -> int:
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def crc16_ccitt_false(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def e2e_counter(frame_id: int, data: bytes) -> int:
    # bits 52..55 in the two frames with an 11-bit tick, bits 48..51 otherwise
    return data[6] >> 4 if frame_id in (ODOMETRY, HEADER) else data[6] & 0x0F


@dataclass
class Capture:
    returncode: int
    elapsed_s: float
    messages: list[can.Message]
    decoded: str
    stderr: str


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> Capture:
    if importlib.util.find_spec("carslam.commands.fake_stm32") is None:
        pytest.skip("carslam fake-stm32 is not built yet (carslam/commands/fake_stm32.py)")
    if not DBC.is_file():
        pytest.skip(f"{DBC} is not there yet")
    out = tmp_path_factory.mktemp("capture")
    # 8 MiB receive buffers (candump -r): a capture that is starved of CPU for a while (a loaded
    # machine, the single guest CPU) must not drop frames -- see guest_rcvbuf.py
    rcvbuf = ["-r", str(CAPTURE_RCVBUF_BYTES)]
    logger = subprocess.Popen(["candump", *rcvbuf, "-l", CHANNEL], cwd=out)
    screen_path = out / "candump.txt"
    with screen_path.open("wb") as screen_file:
        dump = subprocess.Popen(["candump", *rcvbuf, CHANNEL], stdout=screen_file)
    wait_for_raw_receivers(CHANNEL, 2)  # both candump sockets bound before the first frame
    carslam = Path(sys.executable).with_name("carslam")
    t0 = time.monotonic()
    argv = ["fake-stm32", "--interface", "socketcan", "--channel", CHANNEL]
    run = subprocess.run(
        [str(carslam), *argv, "--duration", f"{DURATION_S:g}"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    elapsed_s = time.monotonic() - t0
    time.sleep(0.3)
    for proc in (logger, dump):
        proc.send_signal(signal.SIGINT)
    for proc in (logger, dump):
        proc.wait(timeout=60)
    decoded_path = out / "decoded.txt"
    with screen_path.open("rb") as screen_file, decoded_path.open("wb") as decoded_file:
        subprocess.run(
            [sys.executable, "-m", "cantools", "decode", str(DBC)],
            stdin=screen_file,
            stdout=decoded_file,
            timeout=300,
            check=True,
        )
    logs = sorted(out.glob("candump-*.log"))
    assert len(logs) == 1, f"candump -l wrote {logs}"
    with can.CanutilsLogReader(str(logs[0])) as reader:
        messages = list(reader)
    return Capture(run.returncode, elapsed_s, messages, decoded_path.read_text(), run.stderr)


def test_fake_stm32_runs_for_its_duration(capture: Capture) -> None:
    assert capture.returncode == 0, capture.stderr
    # wall time includes the CLI's start-up in the one-CPU guest; the frames' span is
    # checked against the duration in test_rates_match_the_protocol
    assert capture.elapsed_s >= DURATION_S - 0.2


def test_only_stm32_frames_classic_8_byte_standard(capture: Capture) -> None:
    ids = Counter(m.arbitration_id for m in capture.messages)
    assert set(ids) <= STM32_IDS, f"unexpected identifiers {set(ids) - STM32_IDS}"
    assert all(not m.is_extended_id and not m.is_fd and m.dlc == 8 for m in capture.messages)


def test_rates_match_the_protocol(capture: Capture) -> None:
    ids = Counter(m.arbitration_id for m in capture.messages)
    wall_span_s = capture.messages[-1].timestamp - capture.messages[0].timestamp
    assert wall_span_s >= DURATION_S - 0.5
    # rates on the STM32's own clock (100 Hz odometry, every 10 ms: checked below), so that a
    # capture delayed by a loaded machine does not look like a wrong rate
    stm32_span_s = (ids[ODOMETRY] - 1) * 0.010
    assert stm32_span_s == pytest.approx(DURATION_S, abs=0.5)
    assert ids[STATUS] == pytest.approx(10 * stm32_span_s, abs=2)  # 10 Hz
    assert ids[HEADER] == pytest.approx(5.5 * stm32_span_s, abs=2)  # 5.5 Hz lidar
    assert ids[SEGMENT] == pytest.approx(120 * ids[HEADER], abs=120)  # 360 bins / 3 each


def test_alive_counters_show_no_lost_frame(capture: Capture) -> None:
    last: dict[int, int] = {}
    for m in capture.messages:
        if m.arbitration_id == SEGMENT:
            continue
        c = e2e_counter(m.arbitration_id, bytes(m.data))
        if m.arbitration_id in last:
            assert c == (last[m.arbitration_id] + 1) % 16, f"{NAMES[m.arbitration_id]} at {m}"
        last[m.arbitration_id] = c


def test_every_e2e_frame_has_a_valid_crc(capture: Capture) -> None:
    checked = 0
    for m in capture.messages:
        if m.arbitration_id == SEGMENT:
            continue
        data = bytes(m.data)
        ident = m.arbitration_id.to_bytes(2, "little")
        assert data[7] == crc8_sae_j1850(ident + data[:7]), f"bad CRC in {m}"
        checked += 1
    assert checked > 300


def test_odometry_tick_advances_10_ms(capture: Capture) -> None:
    ticks = [
        int.from_bytes(bytes(m.data)[5:7], "little") & 0x7FF
        for m in capture.messages
        if m.arbitration_id == ODOMETRY
    ]
    steps = {(b - a) % 2048 for a, b in itertools.pairwise(ticks)}
    assert steps == {10}


def test_complete_revolutions_match_their_trailer(capture: Capture) -> None:
    headers: dict[int, bytes] = {}
    segments: dict[int, dict[int, bytes]] = defaultdict(dict)
    checked = 0
    for m in capture.messages:
        data = bytes(m.data)
        if m.arbitration_id == HEADER:
            headers[data[0]] = data
            segments[data[0]] = {}
        elif m.arbitration_id == SEGMENT:
            segments[data[0]][data[1]] = data[2:8]
        elif m.arbitration_id == TRAILER and data[0] in headers:
            scan_id = data[0]
            n_bins = int.from_bytes(headers[scan_id][1:3], "little")
            got = segments[scan_id]
            assert data[1] == len(got) == n_bins // 3
            ranges = b"".join(got[i] for i in range(n_bins // 3))
            assert int.from_bytes(data[2:4], "little") == crc16_ccitt_false(ranges)
            checked += 1
    assert checked >= int(5.5 * DURATION_S) - 3


def test_cantools_decodes_the_same_frames_by_name(capture: Capture) -> None:
    ids = Counter(m.arbitration_id for m in capture.messages)
    for ident, name in NAMES.items():
        found = len(re.findall(rf"\b{name}\(", capture.decoded))
        assert found == ids[ident], f"{name}: decoded {found}, candump -l logged {ids[ident]}"
    assert "gyro_z:" in capture.decoded and "deg/s" in capture.decoded
    assert "Unknown frame id" not in capture.decoded
