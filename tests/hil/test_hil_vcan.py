"""Hardware-in-the-loop tests on a real SocketCAN ``vcan0`` inside a User-Mode Linux guest.

Guests are booted for the whole module (tools/uml/umlcan.py), each running one pytest
session: one for our guest-side modules ``tests/hil/guest_*.py`` (kernel default buffers; the
daemon's and the explorer's timed sessions, guest_daemon.py and guest_explore.py, get a guest
each), one for the fake STM32's bus-level tests ``tests/stm32/test_bus_*.py`` with
``CARSLAM_TEST_INTERFACE=socketcan CARSLAM_TEST_CHANNEL=vcan0`` -- the same test bodies that
run on python-can's virtual bus otherwise (python-can's back2back pattern).  The host tests
below read the sessions' JUnit XML and fail with the guest's own failure messages.  A few more
tests boot their own short guests to check the harness itself (exit status, cwd/environment,
timeout, boot failure, cleanup).

Without linux.uml the module is skipped with the reason; under CI=true it fails instead.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import psutil
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
IN_CI = os.environ.get("CI", "") == "true"
pytestmark = [pytest.mark.hil, pytest.mark.slow]


def _load_umlcan() -> ModuleType:
    spec = importlib.util.spec_from_file_location("umlcan", REPO / "tools" / "uml" / "umlcan.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("umlcan", module)
    spec.loader.exec_module(module)
    return module


umlcan = _load_umlcan()


def require_guest() -> None:
    reason = umlcan.unavailable_reason()
    if reason is None:
        return
    if IN_CI:
        pytest.fail(f"CI=true but no UML guest can boot: {reason}")
    pytest.skip(f"no UML guest: {reason}")


@dataclass
class Case:
    module: str
    name: str
    outcome: str  # passed / failed / error / skipped
    message: str


@dataclass
class GuestSession:
    result: object
    cases: list[Case]
    log: str

    def of(self, module: str) -> list[Case]:
        return [c for c in self.cases if c.module == module]


def _parse_junit(path: Path) -> list[Case]:
    cases = []
    for tc in ET.parse(path).getroot().iter("testcase"):
        module = tc.get("classname", "").rsplit(".", 1)[-1]
        outcome, message = "passed", ""
        for kind in ("failure", "error", "skipped"):
            node = tc.find(kind)
            if node is not None:
                outcome = "failed" if kind == "failure" else kind
                message = (node.get("message") or "") + "\n" + (node.text or "")
                break
        cases.append(Case(module, tc.get("name", "?"), outcome, message.strip()))
    return cases


def stm32_bus_modules() -> list[Path]:
    return sorted((REPO / "tests" / "stm32").glob("test_bus_*.py"))


def run_guest_session(out: Path, modules: list[Path], options: object, label: str) -> GuestSession:
    """Boot one guest and run one pytest session over ``modules`` in it."""
    junit, log = out / f"{label}.xml", out / f"{label}.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    env.update(CARSLAM_TEST_INTERFACE="socketcan", CARSLAM_TEST_CHANNEL="vcan0")
    argv = [sys.executable, "-m", "pytest", "-q", "--color=no", "-p", "no:cacheprovider"]
    argv += ["-m", "not without_socketcan"]  # the guest has SocketCAN: those only skip there
    argv += ["-o", "junit_family=xunit2", f"--junitxml={junit}", f"--rootdir={REPO}"]
    # the guest's tmp_path folders on the host (hostfs), kept for a look after a failure: e.g.
    # guest_daemon.py's session (CARSLAM_HIL_DAEMON_SESSION=<its daemon0> judges it again)
    argv += [f"--basetemp={out / (label + '-tmp')}"]
    argv += [str(m) for m in modules]
    with log.open("w", encoding="utf-8") as fh:
        result = umlcan.run(argv, cwd=REPO, env=env, output=fh, options=options)
    text = log.read_text(encoding="utf-8")
    print(f"HIL guest session {label}: {result.elapsed_s:.1f} s, exit {result.returncode}")
    if not result.reported or not junit.is_file():
        tail = "\n".join(result.boot_log[-40:])
        pytest.fail(f"guest session {label} gave no result (exit {result.returncode}):\n{tail}")
    return GuestSession(result, _parse_junit(junit), text)


#: the daemon end to end (guest_daemon.py) and the explorer end to end (guest_explore.py): a
#: guest each, their bounds timed on real clocks.  The explorer's runs only on request
#: (``make hil-explore``): in the office world (``fake-stm32 --world office``) it has not yet
#: passed -- every session so far ran on a loaded machine whose other jobs left the guest a
#: third of a core, and stopped when the firmware's deadman tripped and the explorer paused for
#: the re-arm (docs/hil.md)
DAEMON_MODULE = HERE / "guest_daemon.py"
EXPLORE_MODULE = HERE / "guest_explore.py"
HIL_EXPLORE = os.environ.get("CARSLAM_HIL_EXPLORE", "") == "1"


@pytest.fixture(scope="module")
def guest(tmp_path_factory: pytest.TempPathFactory) -> GuestSession:
    """Our guest-side modules, with the kernel's default socket buffers."""
    require_guest()
    timed = (DAEMON_MODULE, EXPLORE_MODULE)  # in guests of their own
    modules = [m for m in sorted(HERE.glob("guest_*.py")) if m not in timed]
    return run_guest_session(
        tmp_path_factory.mktemp("hil"), modules, umlcan.GuestOptions(), "guest"
    )


def run_timed_session(
    tmp_path_factory: pytest.TempPathFactory, module: Path, label: str
) -> GuestSession:
    """``module`` in a guest of its own, pinned to one host CPU like every guest
    (:func:`umlcan.guest_cpu`: unpinned, its system calls cost ~4x as much and the session's
    processes no longer fit in the guest's CPU)."""
    require_guest()
    return run_guest_session(tmp_path_factory.mktemp("hil"), [module], umlcan.GuestOptions(), label)


@pytest.fixture(scope="module")
def daemon_guest(tmp_path_factory: pytest.TempPathFactory) -> GuestSession:
    """guest_daemon.py in a guest of its own (also ``make hil-daemon``, alone)."""
    return run_timed_session(tmp_path_factory, DAEMON_MODULE, "daemon")


#: the explorer's kernels and the simulator's (numba JIT, cache=True) compiled -- or found in
#: the cache -- on the host, in a process of its own: the cache is in the checkout, which the
#: guest shares, so the daemon and the fake STM32 (``--world``) in the guest only load them
#: (compiling them on the guest's one CPU takes a minute)
COMPILE_EXPLORE_KERNELS = (
    "from carslam.explore import kernels; kernels.warm_up(); "
    "from carslam.sim import kernels as sim_kernels; sim_kernels.warm_up()"
)


@pytest.fixture(scope="module")
def explore_guest(tmp_path_factory: pytest.TempPathFactory) -> GuestSession:
    """guest_explore.py in a guest of its own, on request (``make hil-explore``)."""
    if not HIL_EXPLORE:
        pytest.skip(
            "guest_explore.py on vcan0 runs with CARSLAM_HIL_EXPLORE=1 (`make hil-explore`): "
            "it has not passed reliably yet: on a loaded machine the guest gets too little CPU, "
            "the firmware's deadman trips and the explorer pauses for a re-arm (docs/hil.md)"
        )
    subprocess.run([sys.executable, "-c", COMPILE_EXPLORE_KERNELS], check=True, timeout=600)
    return run_timed_session(tmp_path_factory, EXPLORE_MODULE, "explore")


def daemon_receive_buffer_bytes() -> int:
    from carslam.config import build
    from carslam.sensor.config import CanConfig

    return int(build(CanConfig, {}).receive_buffer_bytes)


@pytest.fixture(scope="module")
def stm32_guest(tmp_path_factory: pytest.TempPathFactory) -> GuestSession:
    """The fake STM32's bus tests.  Their host side stands for the daemon, whose SocketCAN
    socket has ``[can] receive_buffer_bytes``: the guest's default receive buffer is set to
    that (with the kernel's 212992 bytes, a test that reads only after a burst loses frames
    past ~278, as guest_rcvbuf.py shows)."""
    require_guest()
    modules = stm32_bus_modules()
    if not modules:
        pytest.skip("no tests/stm32/test_bus_*.py yet: nothing to run on socketcan")
    options = umlcan.GuestOptions(rmem_default_bytes=daemon_receive_buffer_bytes())
    return run_guest_session(tmp_path_factory.mktemp("hil"), modules, options, "stm32")


def assert_all_passed(session: GuestSession, module: str, at_least: int) -> None:
    cases = session.of(module)
    assert len(cases) >= at_least, f"{module}: {len(cases)} tests ran in the guest\n{session.log}"
    bad = [c for c in cases if c.outcome in ("failed", "error")]
    assert not bad, "\n\n".join(f"{c.module}::{c.name} {c.outcome}:\n{c.message}" for c in bad)
    skipped = [c for c in cases if c.outcome == "skipped"]
    if skipped and len(skipped) == len(cases):
        pytest.skip(f"{module} skipped in the guest: {skipped[0].message}")
    assert not skipped, f"{module}: skipped in the guest: {[c.name for c in skipped]}"


def test_python_can_socketcan_on_vcan0(guest: GuestSession) -> None:
    assert_all_passed(guest, "guest_socketcan", at_least=6)


def test_receive_buffer_decides_burst_loss(guest: GuestSession) -> None:
    assert_all_passed(guest, "guest_rcvbuf", at_least=4)


def test_fake_stm32_captured_with_candump_and_cantools(guest: GuestSession) -> None:
    assert_all_passed(guest, "guest_capture", at_least=8)


def test_daemon_end_to_end_on_vcan0(daemon_guest: GuestSession) -> None:
    assert_all_passed(daemon_guest, "guest_daemon", at_least=11)


def test_explore_end_to_end_on_vcan0(explore_guest: GuestSession) -> None:
    assert_all_passed(explore_guest, "guest_explore", at_least=8)


@pytest.mark.parametrize("module", [p.stem for p in stm32_bus_modules()] or ["(none)"])
def test_stm32_bus_tests_on_socketcan(stm32_guest: GuestSession, module: str) -> None:
    assert_all_passed(stm32_guest, module, at_least=1)


# --- the harness itself: short guests of their own --------------------------------------


def test_exit_status_cwd_environment_and_hostfs(tmp_path: Path) -> None:
    require_guest()
    script = (
        'test "$PWD" = "$EXPECT_CWD" || exit 10; '
        'test "$CARSLAM_HIL_PROBE" = "a b;c" || exit 11; '
        'test "$CARSLAM_UML_GUEST" = 1 || exit 12; '
        'test -z "${LD_PRELOAD:-}" || exit 13; '
        'grep -qxF "$EXPECT_MODEL" /proc/cpuinfo || exit 15; '  # the host's CPU, not "UML"
        "ip link show vcan0 >/dev/null || exit 14; "
        "uname -r > from-guest.txt; echo guest-says-hello; exit 7"
    )
    model = next(
        (
            line
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        "",
    )
    env = dict(os.environ, EXPECT_CWD=str(tmp_path), CARSLAM_HIL_PROBE="a b;c", EXPECT_MODEL=model)
    result = umlcan.run(["bash", "-c", script], cwd=tmp_path, env=env, capture=True)
    assert result.reported and result.returncode == 7, result.boot_log[-20:]
    assert result.output == ["guest-says-hello"]
    # the guest's root is the host's /: what it wrote is here, and it is the UML kernel
    assert (tmp_path / "from-guest.txt").read_text().strip() != os.uname().release
    assert not Path(result.work_dir).exists()


def test_timeout_stops_the_guest_and_leaves_nothing(tmp_path: Path) -> None:
    require_guest()
    options = umlcan.GuestOptions(timeout_s=4.0)
    result = umlcan.run(["sleep", "120"], options=options, cwd=tmp_path, capture=True)
    assert result.timed_out and result.returncode == umlcan.EXIT_TIMEOUT
    assert result.elapsed_s < 4.0 + options.term_grace_s + 5
    assert not Path(result.work_dir).exists()
    leftovers = [
        p.pid
        for p in psutil.process_iter(["cmdline"])
        if any(result.work_dir in arg for arg in (p.info["cmdline"] or []))
    ]
    assert leftovers == []


def test_guest_setup_failure_is_reported_not_hidden(tmp_path: Path) -> None:
    require_guest()
    options = umlcan.GuestOptions(vcan=("vcan0", "x" * 20), timeout_s=60)  # IFNAMSIZ is 16
    result = umlcan.run(["true"], options=options, cwd=tmp_path, capture=True)
    assert not result.reported and result.returncode == umlcan.EXIT_NO_STATUS
    assert any("creating " + "x" * 20 + " failed" in line for line in result.boot_log)
    assert result.output == []  # the command never started


def _guest_affinities(pin: bool, tmp_path: Path) -> tuple[Any, dict[int, set[int]]]:
    """Run a guest (``sleep 2``) and collect the CPU affinity of each of its host processes
    (linux.uml and the processes it forks for the guest's programs: their command line is
    linux.uml's, with our ``umid``)."""
    umid = f"umid=carslam-{os.getpid()}"
    seen: dict[int, set[int]] = {}
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            for p in psutil.process_iter(["cmdline"]):
                if umid in (p.info["cmdline"] or []):
                    with contextlib.suppress(psutil.Error):
                        seen[p.pid] = set(p.cpu_affinity())
            time.sleep(0.1)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        result = umlcan.run(
            ["sleep", "2"], options=umlcan.GuestOptions(pin=pin, timeout_s=60), cwd=tmp_path,
            capture=True,
        )  # fmt: skip
    finally:
        done.set()
        watcher.join(timeout=5)
    return result, seen


def test_the_guest_runs_pinned_to_one_host_cpu(tmp_path: Path) -> None:
    require_guest()
    result, seen = _guest_affinities(True, tmp_path)
    assert result.reported and result.returncode == 0, result.boot_log[-20:]
    assert result.cpu == max(os.sched_getaffinity(0))
    assert len(seen) >= 2, f"the guest's host processes: {seen}"  # the UML kernel + a guest process
    assert all(cpus == {result.cpu} for cpus in seen.values()), seen
    result, seen = _guest_affinities(False, tmp_path)
    assert result.cpu is None and seen
    assert all(cpus == os.sched_getaffinity(0) for cpus in seen.values()), seen
