"""systemd/ units: ``systemd-analyze verify`` must be silent, and the unit must match the daemon.

``verify`` checks that every ExecStart= binary exists and is executable, so the units are
verified *unchanged* inside a scratch root (``--root``): the host's own unit directory (for
sysinit.target & co.), our units in ``etc/systemd/system``, and an executable stub at every
absolute program path the units name (``/opt/carslam/venv/bin/carslam``, ``/sbin/ip``).  Any line
verify prints fails the test.  Two negative controls prove the check can fail.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
UNIT_DIR = REPO / "systemd"
UNITS = ("carslam.service", "carslam-can0.service")
NETWORK = UNIT_DIR / "80-can0.network"
IN_CI = os.environ.get("CI", "") == "true"
HOST_UNIT_DIRS = (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system"))
NETWORKD = (Path("/usr/lib/systemd/systemd-networkd"), Path("/lib/systemd/systemd-networkd"))


def need(path_or_tool: str) -> str:
    found = shutil.which(path_or_tool)
    if found is None:
        if IN_CI:
            pytest.fail(f"CI=true but {path_or_tool} is missing (tools/install-system-deps.sh)")
        pytest.skip(f"{path_or_tool} not installed")
    return found


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """section -> key -> values (keys may repeat, as in systemd)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"assignment outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit[section][key]
    assert len(values) == 1, f"{section}.{key} given {len(values)} times"
    return values[0]


def exec_programs(text: str) -> set[str]:
    """Absolute program paths of Exec*= lines (without the -@:+! prefixes)."""
    progs = set()
    for m in re.finditer(r"^Exec\w+=([-@:+!]*)(\S+)", text, flags=re.MULTILINE):
        if m.group(2).startswith("/"):
            progs.add(m.group(2))
    return progs


def make_root(tmp: Path, units: dict[str, str], *, stubs: bool = True) -> Path:
    host_units = next((d for d in HOST_UNIT_DIRS if (d / "sysinit.target").is_file()), None)
    if host_units is None:
        pytest.skip("no systemd unit directory on this machine")
    root = tmp / "root"
    shutil.copytree(host_units, root / "usr/lib/systemd/system", symlinks=True)
    etc = root / "etc/systemd/system"
    etc.mkdir(parents=True)
    for name, text in units.items():
        (etc / name).write_text(text)
        for prog in exec_programs(text) if stubs else ():
            stub = root / prog.lstrip("/")
            stub.parent.mkdir(parents=True, exist_ok=True)
            stub.write_text("#!/bin/sh\nexit 0\n")
            stub.chmod(0o755)
    return root


def verify(root: Path, names: list[str]) -> subprocess.CompletedProcess[str]:
    analyze = need("systemd-analyze")
    env = dict(os.environ, SYSTEMD_LOG_LEVEL="notice", SYSTEMD_COLORS="0")
    return subprocess.run(
        [analyze, "verify", f"--root={root}", *names],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        check=False,
    )


def our_units() -> dict[str, str]:
    return {name: (UNIT_DIR / name).read_text() for name in UNITS}


def test_units_verify_without_any_warning(tmp_path: Path) -> None:
    proc = verify(make_root(tmp_path, our_units()), list(UNITS))
    out = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 0 and out == "", out


def test_verify_reports_a_misspelt_key(tmp_path: Path) -> None:
    units = our_units()
    units["carslam.service"] = units["carslam.service"].replace(
        "ProtectSystem=strict", "ProtectSytem=strict"
    )
    proc = verify(make_root(tmp_path, units), ["carslam.service"])
    assert "ProtectSytem" in proc.stdout + proc.stderr


def test_verify_reports_a_missing_executable(tmp_path: Path) -> None:
    proc = verify(make_root(tmp_path, our_units(), stubs=False), ["carslam.service"])
    assert "/opt/carslam/venv/bin/carslam" in proc.stdout + proc.stderr


def test_security_exposure_is_low(tmp_path: Path) -> None:
    analyze = need("systemd-analyze")
    root = make_root(tmp_path, our_units())
    proc = subprocess.run(
        [analyze, "security", "--offline=yes", f"--root={root}", "--no-pager", "carslam.service"],
        capture_output=True,
        text=True,
        env=dict(os.environ, SYSTEMD_COLORS="0"),
        timeout=60,
        check=False,
    )
    m = re.search(r"Overall exposure level for carslam\.service: ([0-9.]+)", proc.stdout)
    assert m, proc.stdout + proc.stderr
    assert float(m.group(1)) <= 2.0, proc.stdout


def test_service_contract() -> None:
    unit = parse_unit((UNIT_DIR / "carslam.service").read_text())
    svc = unit["Service"]
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    assert one(unit, "Service", "ExecStart") == (
        "/opt/carslam/venv/bin/carslam run --config /etc/carslam/carslam.toml"
    )
    assert one(unit, "Service", "Restart") == "on-failure"
    assert one(unit, "Service", "StateDirectory") == "carslam"
    assert one(unit, "Service", "CacheDirectory") == "carslam"
    assert "NUMBA_CACHE_DIR=/var/cache/carslam/numba" in svc["Environment"]
    assert one(unit, "Service", "DynamicUser") == "yes"
    families = set(one(unit, "Service", "RestrictAddressFamilies").split())
    assert families == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK"}
    for key, value in {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "LockPersonality": "yes",
        "SystemCallArchitectures": "native",
        "ProtectKernelTunables": "yes",
        "ProtectKernelModules": "yes",
        "ProtectKernelLogs": "yes",
    }.items():
        assert one(unit, "Service", key) == value, key
    # the numba JIT needs writable-then-executable memory
    assert "MemoryDenyWriteExecute" not in svc
    assert "ProcSubset" not in svc  # LLVM reads /proc/cpuinfo to pick the target CPU
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_service_network_credentials_and_clock() -> None:
    unit = parse_unit((UNIT_DIR / "carslam.service").read_text())
    svc = unit["Service"]
    assert "time-sync.target" in one(unit, "Unit", "After").split()
    creds = {c.lstrip("-").split(":", 1)[0]: c.split(":", 1)[1] for c in svc["LoadCredential"]}
    assert creds == {
        "server.key_secret": "/etc/carslam/keys/server.key_secret",
        "clients": "/etc/carslam/keys/clients",
    }
    assert one(unit, "Service", "SocketBindAllow") == "tcp:7700-7701"
    assert one(unit, "Service", "SocketBindDeny") == "any"
    assert one(unit, "Service", "IPAddressDeny") == "any"
    assert "localhost" in one(unit, "Service", "IPAddressAllow").split()
    # the ports the unit allows are the example config's
    import tomllib

    example = tomllib.loads((UNIT_DIR / "carslam.toml").read_text())["transport"]
    ports = {int(example[k].rsplit(":", 1)[1]) for k in ("pub_endpoint", "router_endpoint")}
    assert ports == {7700, 7701}


def test_example_config_binds_loopback_or_requires_curve() -> None:
    import tomllib

    from carslam.transport.curve import is_loopback

    t = tomllib.loads((UNIT_DIR / "carslam.toml").read_text())["transport"]
    for key in ("pub_endpoint", "router_endpoint"):
        assert is_loopback(t[key]) or t["curve_server_secret_key_file"], key


def _seconds(value: str) -> float:
    m = re.fullmatch(r"([0-9.]+)\s*(ms|s|min)?", value)
    assert m, value
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "min": 60.0, None: 1.0}[m.group(2)]


def _daemon_defaults() -> dict[str, float]:
    try:
        from carslam.config import build
        from carslam.daemon_config import DaemonConfig
    except ImportError:
        pytest.skip("carslam.daemon_config is not built yet")
    cfg = build(DaemonConfig, {})
    return {"shutdown_timeout_s": cfg.shutdown_timeout_s, "slam_stuck_s": cfg.slam_stuck_s}


def test_timeouts_fit_the_daemon() -> None:
    unit = parse_unit((UNIT_DIR / "carslam.service").read_text())
    daemon = _daemon_defaults()
    assert _seconds(one(unit, "Service", "TimeoutStopSec")) > daemon["shutdown_timeout_s"]
    # the daemon pings every WatchdogSec/2; a stuck SLAM worker (slam_stuck_s) stops the
    # pings and the watchdog restarts it: the restart comes slam_stuck_s + WatchdogSec late
    watchdog_s = _seconds(one(unit, "Service", "WatchdogSec"))
    assert watchdog_s >= 2.0
    assert daemon["slam_stuck_s"] + watchdog_s <= 60.0
    assert _seconds(one(unit, "Service", "TimeoutStartSec")) >= 120  # first JIT compile


def _budget_cores() -> float:
    example = UNIT_DIR / "carslam.toml"
    if example.is_file():
        slam = tomllib.loads(example.read_text()).get("slam", {})
        if "cpu_budget_cores" in slam:
            return float(slam["cpu_budget_cores"])
    from carslam.config import build
    from carslam.mapping.config import SlamConfig

    return float(build(SlamConfig, {}).cpu_budget_cores)


def test_cpu_limits_leave_room_for_the_slam_budget() -> None:
    unit = parse_unit((UNIT_DIR / "carslam.service").read_text())
    budget = _budget_cores()
    quota = one(unit, "Service", "CPUQuota")
    assert quota.endswith("%")
    # the budget plus ~0.5 core for the event loop, CAN decoding and ZeroMQ
    assert float(quota[:-1]) >= 100.0 * (budget + 0.5)
    cores = {int(c) for c in one(unit, "Service", "CPUAffinity").split()}
    assert cores <= {0, 1, 2, 3}  # the i.MX6 Quad
    assert len(cores) >= math.ceil(budget) + 1  # kernel threads + the event loop


def test_can0_network_keys_are_known_to_networkd() -> None:
    networkd = next((p for p in NETWORKD if p.is_file()), None)
    if networkd is None:
        if IN_CI:
            pytest.fail("CI=true but systemd-networkd is missing")
        pytest.skip("systemd-networkd not installed")
    # networkd's parser table holds every "Section.Key" it accepts as a string
    known = networkd.read_bytes()
    net = parse_unit(NETWORK.read_text())
    for section, keys in net.items():
        for key in keys:
            assert b"\0" + f"{section}.{key}".encode() + b"\0" in known, f"{section}.{key}"
    assert one(net, "Match", "Name") == "can0"
    assert one(net, "CAN", "BitRate") == "500K"
    assert _seconds(one(net, "CAN", "RestartSec")) == pytest.approx(0.1)
    assert one(net, "Link", "RequiredForOnline") == "no"


def test_oneshot_alternative_sets_the_same_bus_parameters() -> None:
    unit = parse_unit((UNIT_DIR / "carslam-can0.service").read_text())
    net = parse_unit(NETWORK.read_text())
    commands = " ".join(unit["Service"]["ExecStart"])
    assert "bitrate 500000" in commands
    assert net["CAN"]["BitRate"] == ["500K"]
    assert f"restart-ms {round(_seconds(net['CAN']['RestartSec'][0]) * 1000)}" in commands
    assert f"sample-point {float(net['CAN']['SamplePoint'][0].rstrip('%')) / 100:g}" in commands
    assert one(unit, "Service", "Type") == "oneshot"


def test_exec_start_matches_the_cli_and_the_example_config_validates() -> None:
    unit = parse_unit((UNIT_DIR / "carslam.service").read_text())
    argv = one(unit, "Service", "ExecStart").split()
    assert argv[1:3] == ["run", "--config"]
    from carslam.cli import build_parser

    args = build_parser(argv[1:3]).parse_args([*argv[1:3], str(UNIT_DIR / "carslam.toml")])
    assert str(args.config).endswith("carslam.toml")
    # the file the unit points at is installed from systemd/carslam.toml: it must validate
    from carslam.config import load_config

    cfg = load_config(UNIT_DIR / "carslam.toml")
    assert cfg.can.interface == "socketcan" and cfg.can.channel == "can0"
