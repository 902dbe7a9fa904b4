"""Run a command inside a User-Mode Linux guest that has a real SocketCAN ``vcan0``.

Many build and CI kernels have no CAN (``socket(AF_CAN)`` fails with EAFNOSUPPORT, ``ip link add
type vcan`` fails).  Debian's ``user-mode-linux`` package ships a Linux 6.1 kernel that runs as
an ordinary process (``linux.uml``) together with the ``can``, ``can-raw``, ``can-bcm``,
``can-dev`` and ``vcan`` modules, and it can mount the host's ``/`` as its own root file system
(hostfs).  So a test can boot a guest in about two seconds, bring up ``vcan0`` there, and run the
host's own Python and virtualenv against a real kernel CAN stack -- the same ``AF_CAN`` socket
code path as the car's ``can0``.

    python tools/uml/umlcan.py -- python -m pytest tests/hil -q
    python tools/uml/umlcan.py --rmem-max 16777216 --timeout 300 -- candump -n 10 vcan0

How a run works:

1. ``xstate_shim.c`` (beside this file) is compiled into the run's work directory and
   LD_PRELOADed into ``linux.uml``; it fixes the XSAVE-size mismatch that kills stock UML on some
   hosts (see its header) and passes everything through on others.
2. The command (argv), working directory and environment are written NUL-separated into the work
   directory, and a small bash script becomes the guest's ``init`` (PID 1): it mounts
   proc/sysfs (the host's ``/proc/cpuinfo`` bind-mounted over UML's: the guest's programs run on
   the host's CPU), private tmpfs on ``/run``, ``/dev/shm`` (if any) and the guest's ``TMPDIR``;
   sets ``net.core.rmem_max`` (and optionally ``rmem_default``), ``insmod``s the CAN modules by full
   path (the host has no ``/lib/modules`` for the UML kernel, so ``modprobe`` cannot find them),
   creates the vcan links, runs the command with stdin from /dev/null, writes its exit status to
   a file the host reads, then powers the guest off.  PID 1 never exits by itself (that would
   panic the guest kernel).
3. ``linux.uml mem=... root=/dev/root rootfstype=hostfs rootflags=/ rw init=... con0=null,fd:1
   con=null uml_dir=WORK umid=...`` boots it; the guest console is linux.uml's stdout.  The boot
   chatter is dropped: the harness forwards only what is printed between the init script's start
   and end markers (and shows the whole log when the guest dies before the command starts).
4. On timeout the guest gets SIGTERM (UML then halts and reaps its helper processes), SIGKILL on
   its process group only after a grace period.  ``uml_dir`` is inside the work directory, which
   is always removed: a run leaves nothing behind (no ``~/.uml``, no temp files).

Exit status of the CLI: the command's own; 124 on timeout; 125 when the guest reported none
(boot failure; the boot log is printed); 2 for a usage error or a missing prerequisite.

linux.uml and with it every process of the guest is pinned to one host CPU (``--cpu``;
:func:`guest_cpu` says why: system calls in the guest cost a quarter as much).

Inside the guest ``CARSLAM_UML_GUEST=1`` is set.  The guest has one CPU; its root is the host's
``/`` read-write, so files written there are on the host.

References: Documentation/virt/uml/user_mode_linux_howto_v2.rst (hostfs, ubd, con options);
Documentation/networking/can.rst (SocketCAN, vcan); Debian package ``user-mode-linux``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

HERE = Path(__file__).resolve().parent
SHIM_SOURCE = HERE / "xstate_shim.c"

#: where Debian installs the UML kernel; ``CARSLAM_LINUX_UML`` overrides it
DEFAULT_LINUX_UML = Path("/usr/bin/linux.uml")
#: where Debian installs its modules: <dir>/<kernel release>/kernel/...
UML_MODULES_DIR = Path("/usr/lib/uml/modules")
#: load order matters: can before can-raw/can-bcm, can-dev before vcan
CAN_MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "net/can/can-bcm.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
)
#: host programs the guest init needs (absolute paths: PID 1 has no useful PATH at first)
GUEST_TOOLS = ("/bin/bash", "/sbin/insmod", "/sbin/ip", "/bin/mount")

EXIT_TIMEOUT = 124
EXIT_NO_STATUS = 125
EXIT_USAGE = 2

#: environment variables never passed into the guest
_ENV_DROP = frozenset(
    {"LD_PRELOAD", "TMPDIR", "PWD", "OLDPWD", "SHLVL", "_", "TERM", "NOTIFY_SOCKET", "LISTEN_FDS"}
)
_START = "\x1ecarslam-uml: command start"
_END = "\x1ecarslam-uml: command end"


class UmlError(RuntimeError):
    """The guest cannot be started: a prerequisite is missing or the shim does not build."""


@dataclass(frozen=True)
class GuestOptions:
    """How to boot the guest."""

    mem: str = "512M"  # guest RAM (UML's mem= syntax)
    timeout_s: float = 900.0  # wall-clock limit of the whole run, boot included
    term_grace_s: float = 10.0  # after SIGTERM, wait this long before SIGKILL
    rmem_max_bytes: int = 16 * 1024 * 1024  # net.core.rmem_max: the SO_RCVBUF ceiling
    rmem_default_bytes: int | None = None  # net.core.rmem_default; None: kernel default
    vcan: tuple[str, ...] = ("vcan0",)  # vcan links to create and bring up
    linux_uml: Path | None = None  # None: $CARSLAM_LINUX_UML or /usr/bin/linux.uml
    host_cpuinfo: bool = True  # the guest's /proc/cpuinfo is the host's (see _init_script)
    #: pin linux.uml and every process of the guest to one host CPU (:func:`guest_cpu`); None
    #: with ``pin=True``: the last CPU this process may run on
    pin: bool = True
    cpu: int | None = None

    def __post_init__(self) -> None:
        if not self.pin and self.cpu is not None:
            raise UmlError(f"GuestOptions(pin=False, cpu={self.cpu}): a CPU needs pin=True")


@dataclass
class GuestResult:
    """What a guest run produced."""

    returncode: int  # the command's exit status, EXIT_TIMEOUT or EXIT_NO_STATUS
    elapsed_s: float  # wall clock of boot + command + halt
    timed_out: bool = False
    reported: bool = True  # False: the guest never reported an exit status
    output: list[str] = field(default_factory=list)  # command console lines (when captured)
    boot_log: list[str] = field(default_factory=list)  # everything linux.uml printed
    work_dir: str = ""  # the run's (already removed) work directory
    cpu: int | None = None  # the host CPU the guest was pinned to (None: not pinned)


def guest_cpu(options: GuestOptions) -> int | None:
    """The host CPU the guest is pinned to (None: not pinned).

    UML runs each guest process as a host process that the UML kernel (another host process)
    stops and resumes through ptrace at every system call, page fault and timer tick.  Left to
    the host's scheduler, the two sides of that ping-pong land on different CPUs, and each
    hand-over is a cross-CPU wake-up of an idle CPU -- in a virtual machine a wake-up of an idle
    vCPU by the hypervisor.  Measured on a 2-core VM: a ``getppid()`` in the guest took 80-87 us
    unpinned and 17-21 us pinned to one CPU, alternately in one minute.  The guest has one CPU
    anyway, so pinning takes nothing from it; the timed end-to-end sessions (tests/hil) need it.
    """
    if not options.pin:
        return None
    allowed = os.sched_getaffinity(0)
    if options.cpu is None:
        return max(allowed)
    if options.cpu not in allowed:
        raise UmlError(
            f"cannot pin the guest to CPU {options.cpu}: this process may use {sorted(allowed)}"
        )
    return options.cpu


def find_linux_uml(explicit: Path | None = None) -> Path | None:
    """The linux.uml binary to use, or None when there is none."""
    cand = explicit or Path(os.environ.get("CARSLAM_LINUX_UML", str(DEFAULT_LINUX_UML)))
    return cand if cand.is_file() and os.access(cand, os.X_OK) else None


def unavailable_reason(options: GuestOptions | None = None) -> str | None:
    """Why a guest cannot be booted here (one line, with the fix), or None when it can."""
    options = options or GuestOptions()
    try:
        guest_cpu(options)
    except UmlError as exc:
        return str(exc)
    uml = find_linux_uml(options.linux_uml)
    if uml is None:
        where = options.linux_uml or os.environ.get("CARSLAM_LINUX_UML", str(DEFAULT_LINUX_UML))
        return f"{where} not found: install Debian's user-mode-linux (tools/install-system-deps.sh)"
    missing = [t for t in GUEST_TOOLS if not os.access(t, os.X_OK)]
    if missing:
        return f"{', '.join(missing)} missing: install kmod and iproute2"
    if not _module_dirs():
        return f"no UML kernel modules under {UML_MODULES_DIR}: reinstall user-mode-linux"
    if shutil.which("gcc") is None:
        return "gcc not found (needed to build tools/uml/xstate_shim.c): install gcc libc6-dev"
    return None


def _module_dirs() -> list[Path]:
    if not UML_MODULES_DIR.is_dir():
        return []
    return sorted(
        d / "kernel"
        for d in UML_MODULES_DIR.iterdir()
        if all((d / "kernel" / m).is_file() for m in CAN_MODULES)
    )


def build_shim(out_dir: Path) -> Path:
    """Compile xstate_shim.c into ``out_dir``; returns the .so path."""
    so = out_dir / "xstate_shim.so"
    cmd = ["gcc", "-O2", "-Wall", "-shared", "-fPIC", "-o", str(so), str(SHIM_SOURCE), "-ldl"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise UmlError(f"building {SHIM_SOURCE.name} failed:\n{proc.stderr.strip()}")
    return so


def guest_environment(env: Mapping[str, str]) -> dict[str, str]:
    """The environment the command sees in the guest (TMPDIR is set by the init script)."""
    out = {k: v for k, v in env.items() if k not in _ENV_DROP and "\0" not in k + v}
    out["CARSLAM_UML_GUEST"] = "1"
    return out


def _nul_file(path: Path, items: Sequence[str]) -> None:
    path.write_bytes(b"".join(os.fsencode(s) + b"\0" for s in items))


def _init_script(work: Path, options: GuestOptions) -> str:
    """The guest's PID 1.  Every failure ends in a status written to /proc/exitcode."""
    rmem_default = (
        f"echo {options.rmem_default_bytes} > /proc/sys/net/core/rmem_default || fail rmem_default"
        if options.rmem_default_bytes is not None
        else ": kernel default rmem_default"
    )
    links = "\n".join(
        f"/sbin/ip link add dev {name} type vcan && /sbin/ip link set up {name}"
        f' || fail "creating {name} failed"'
        for name in options.vcan
    )
    modules = " ".join(CAN_MODULES)
    # The guest's programs run on the host's CPU (UML executes user code natively), but UML's
    # /proc/cpuinfo names a CPU "UML"; the AOT kernels' stamp (carslam.jit.machine_fingerprint)
    # names the CPU model from /proc/cpuinfo, so they would be refused as "built on another CPU
    # model" and JIT-compiled in the guest (a minute on its one CPU).  A copy of the host's file
    # is bind-mounted over it.
    cpuinfo = (
        'mount --bind "$W/cpuinfo" /proc/cpuinfo || fail "bind-mounting the host cpuinfo"'
        if options.host_cpuinfo
        else ": UML's own /proc/cpuinfo"
    )
    return f"""#!/bin/bash
# carslam UML guest init (PID 1); generated by tools/uml/umlcan.py
W='{work}'
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
halt() {{  # never return: PID 1 exiting panics the guest kernel
  echo "$1" > /proc/exitcode; /sbin/poweroff -f -f; echo o > /proc/sysrq-trigger; sleep 60
}}
fail() {{ echo "umlcan guest: $*" >&2; halt {EXIT_NO_STATUS}; }}
mount -t proc proc /proc || fail "mount /proc"
mount -t sysfs sysfs /sys || fail "mount /sys"
{cpuinfo}
mount -t tmpfs tmpfs /run || fail "mount /run"
[ -d /dev/shm ] && mount -t tmpfs tmpfs /dev/shm
mount -t tmpfs tmpfs "$W/tmp" || fail "mount guest TMPDIR"
stty -F /dev/console -onlcr 2>/dev/null
echo {options.rmem_max_bytes} > /proc/sys/net/core/rmem_max || fail rmem_max
{rmem_default}
/sbin/ip link set lo up || fail "lo up"
M=/usr/lib/uml/modules/$(uname -r)/kernel
for m in {modules}; do /sbin/insmod "$M/$m" || fail "insmod $M/$m failed"; done
{links}
while IFS= read -r -d '' kv; do export "$kv"; done < "$W/env"
export TMPDIR="$W/tmp"
mapfile -d '' -t CMD < "$W/argv"
mapfile -d '' -t CWD < "$W/cwd"
cd "${{CWD[0]}}" || fail "cd ${{CWD[0]}} failed"
echo '{_START}'
"${{CMD[@]}}" < /dev/null
rc=$?
echo '{_END}'
cd /
echo "$rc" > "$W/status"
halt "$rc"
"""


def run(
    argv: Sequence[str],
    *,
    options: GuestOptions | None = None,
    cwd: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    output: TextIO | None = None,
    capture: bool = False,
) -> GuestResult:
    """Boot a guest, run ``argv`` in it and return its exit status.

    ``cwd``/``env`` default to ours.  The command's console lines go to ``output`` (default
    stdout; None with ``capture=True`` keeps them only in the result).
    """
    if not argv:
        raise UmlError("no command given")
    options = options or GuestOptions()
    reason = unavailable_reason(options)
    if reason:
        raise UmlError(reason)
    uml = find_linux_uml(options.linux_uml)
    assert uml is not None
    if output is None and not capture:
        output = sys.stdout
    with tempfile.TemporaryDirectory(prefix="carslam-uml.") as tmp:
        work = Path(tmp)
        (work / "tmp").mkdir()
        (work / "umldir").mkdir()
        if options.host_cpuinfo:
            shutil.copyfile("/proc/cpuinfo", work / "cpuinfo")
        shim = build_shim(work)
        _nul_file(work / "argv", list(argv))
        _nul_file(work / "cwd", [str(Path(cwd or os.getcwd()).resolve())])
        genv = guest_environment(os.environ if env is None else env)
        _nul_file(work / "env", [f"{k}={v}" for k, v in sorted(genv.items())])
        init = work / "init"
        init.write_text(_init_script(work, options), encoding="utf-8")
        init.chmod(0o755)
        host_env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
        host_env["LD_PRELOAD"] = str(shim)
        cmd = [
            str(uml),
            f"mem={options.mem}",
            "root=/dev/root",
            "rootfstype=hostfs",
            "rootflags=/",
            "rw",
            "loglevel=1",
            f"init={init}",
            "con0=null,fd:1",
            "con=null",
            f"uml_dir={work / 'umldir'}",
            f"umid=carslam-{os.getpid()}",
        ]
        return _boot(cmd, host_env, work, options, output, capture)


def _boot(
    cmd: list[str],
    host_env: dict[str, str],
    work: Path,
    options: GuestOptions,
    output: TextIO | None,
    capture: bool,
) -> GuestResult:
    t0 = time.monotonic()
    result = GuestResult(returncode=EXIT_NO_STATUS, elapsed_s=0.0, work_dir=str(work))
    cpu = guest_cpu(options)
    result.cpu = cpu

    def pin() -> None:  # in the child, before exec: every process of the guest inherits it
        assert cpu is not None
        os.sched_setaffinity(0, {cpu})

    try:
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=host_env,
            start_new_session=True,  # our own process group: the guest's helpers die with it
            preexec_fn=pin if cpu is not None else None,
        )
    except (OSError, subprocess.SubprocessError) as exc:
        # a failing preexec_fn surfaces as SubprocessError("Exception occurred in preexec_fn.")
        pinned = f" pinned to CPU {cpu}" if cpu is not None else ""
        raise UmlError(f"cannot start {cmd[0]}{pinned}: {exc}") from exc
    reader = threading.Thread(
        target=_forward, args=(proc, result, output, capture), name="uml-console", daemon=True
    )
    reader.start()
    try:
        proc.wait(timeout=options.timeout_s)
    except subprocess.TimeoutExpired:
        result.timed_out = True
        _stop(proc, options.term_grace_s)
    except BaseException:
        _stop(proc, options.term_grace_s)
        raise
    finally:
        reader.join(timeout=5.0)
    result.elapsed_s = time.monotonic() - t0
    status = work / "status"
    text = status.read_text().strip() if status.is_file() else ""
    if result.timed_out:
        result.returncode, result.reported = EXIT_TIMEOUT, False
    elif text.isdigit():
        result.returncode = int(text)
    else:
        result.reported = False
    return result


def _stop(proc: subprocess.Popen[bytes], grace_s: float) -> None:
    """SIGTERM the guest (UML halts cleanly), SIGKILL its process group after ``grace_s``."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _forward(
    proc: subprocess.Popen[bytes], result: GuestResult, output: TextIO | None, capture: bool
) -> None:
    """Copy the command's console lines (between the markers) to ``output``."""
    assert proc.stdout is not None
    inside = False
    for raw in proc.stdout:
        line = raw.decode("utf-8", "replace").rstrip("\r\n")
        result.boot_log.append(line)
        if line == _START:
            inside = True
            continue
        if line == _END:
            inside = False
            continue
        if not inside:
            continue
        if capture:
            result.output.append(line)
        if output is not None:
            print(line, file=output, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="umlcan.py",
        description="Run CMD inside a User-Mode Linux guest with SocketCAN vcan0 up "
        "(root = the host's /, same cwd and environment). Exit status: CMD's; "
        f"{EXIT_TIMEOUT} on timeout; {EXIT_NO_STATUS} if the guest reported none.",
    )
    parser.add_argument("--mem", default=GuestOptions.mem, help="guest RAM (default %(default)s)")
    parser.add_argument(
        "--timeout",
        type=float,
        default=GuestOptions.timeout_s,
        metavar="S",
        help="wall-clock limit in seconds, then SIGTERM (default %(default)s)",
    )
    parser.add_argument(
        "--rmem-max",
        type=int,
        default=GuestOptions.rmem_max_bytes,
        metavar="BYTES",
        help="guest net.core.rmem_max, the SO_RCVBUF ceiling (default %(default)s)",
    )
    parser.add_argument(
        "--rmem-default",
        type=int,
        default=None,
        metavar="BYTES",
        help="guest net.core.rmem_default (default: the kernel's, 212992)",
    )
    parser.add_argument(
        "--vcan",
        action="append",
        metavar="NAME",
        help="vcan link to create (repeatable; default vcan0)",
    )
    parser.add_argument("--linux-uml", type=Path, default=None, help="linux.uml binary")
    parser.add_argument(
        "--uml-cpuinfo",
        action="store_true",
        help="keep UML's own /proc/cpuinfo (default: the host's, bind-mounted over it)",
    )
    parser.add_argument(
        "--cpu",
        default="auto",
        metavar="N|auto|none",
        help="host CPU to pin the guest to (default auto: the last CPU we may use; none: "
        "not pinned -- system calls in the guest then cost ~4x as much)",
    )
    parser.add_argument("--check", action="store_true", help="only say whether a guest can boot")
    parser.add_argument("command", nargs="*", help="the command, after --")
    args = parser.parse_args(argv)
    for value, name in ((args.rmem_max, "--rmem-max"), (args.rmem_default, "--rmem-default")):
        if value is not None and value < 4096:
            parser.error(f"{name} must be at least 4096 bytes, got {value}")
    # isdecimal, not isdigit: "²" is a digit that int() refuses
    if args.cpu not in ("auto", "none") and not args.cpu.isdecimal():
        parser.error(f"--cpu must be a CPU number, auto or none, got {args.cpu!r}")
    options = GuestOptions(
        pin=args.cpu != "none",
        cpu=int(args.cpu) if args.cpu.isdecimal() else None,
        mem=args.mem,
        timeout_s=args.timeout,
        rmem_max_bytes=args.rmem_max,
        rmem_default_bytes=args.rmem_default,
        vcan=tuple(args.vcan or ("vcan0",)),
        linux_uml=args.linux_uml,
        host_cpuinfo=not args.uml_cpuinfo,
    )
    if args.check:
        reason = unavailable_reason(options)
        print(f"umlcan: {reason or 'ready'}", file=sys.stderr)
        return EXIT_USAGE if reason else 0
    if not args.command:
        parser.error("no command given: umlcan.py [options] -- CMD [ARG...]")
    try:
        result = run(args.command, options=options)
    except UmlError as exc:
        print(f"umlcan: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if result.timed_out:
        print(f"umlcan: timed out after {options.timeout_s:g} s; guest stopped", file=sys.stderr)
    elif not result.reported:
        print("umlcan: the guest reported no exit status; its console:", file=sys.stderr)
        for line in result.boot_log[-40:]:
            print(f"  | {line}", file=sys.stderr)
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
