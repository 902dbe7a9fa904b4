#!/usr/bin/env bash
# Install the Debian (bookworm) packages that `make test` needs; CI runs this as root on a fresh
# machine.  Idempotent and fast when everything is there: `dpkg-query` decides what is missing,
# and only then is `apt-get update` run (once) and the missing packages installed.
#
#   tools/install-system-deps.sh            # the test suite's packages
#   tools/install-system-deps.sh --armhf    # ... plus qemu-user-static, debootstrap and the
#                                           #     armhf cross gcc (tools/armhf)
#   tools/install-system-deps.sh --check    # only list what is missing; exit 1 if anything is
#
# What each package is for:
#   can-utils        candump/cangen/cansend, used inside the UML guest (tests/hil)
#   user-mode-linux  linux.uml + the can/can-raw/vcan modules: a real SocketCAN vcan0 (tests/hil)
#   kmod             insmod, to load those modules inside the guest
#   iproute2         `ip link add type vcan`
#   gcc, libc6-dev   build tools/uml/xstate_shim.c (the UML XSAVE-size shim) and link the
#                    ahead-of-time SLAM kernels (python -m carslam.aot build)
#   g++              numba >= 0.60 compiles a C++ runtime file into the AOT module
#   python3-dev      Python.h for the AOT module built with Debian's numba (tools/bookworm)
#   systemd          systemd-analyze verify/security (tests/systemd)
#   python3-*        Debian's own numba 0.56 / numpy 1.24 / pyzmq 24 / psutil 5.9 / python-can
#                    4.1 / msgpack for the bookworm compatibility run (tools/bookworm)
set -euo pipefail

PKGS=(
  can-utils user-mode-linux kmod iproute2 gcc g++ libc6-dev python3-dev systemd
  python3 python3-venv python3-numba python3-numpy python3-zmq python3-psutil python3-can
  python3-msgpack
)
ARMHF_PKGS=(qemu-user-static debootstrap binutils gcc-arm-linux-gnueabihf g++-arm-linux-gnueabihf)

check_only=0
for arg in "$@"; do
  case "$arg" in
    --armhf) PKGS+=("${ARMHF_PKGS[@]}") ;;
    --check) check_only=1 ;;
    -h | --help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "install-system-deps.sh: unknown option '$arg' (known: --armhf, --check, --help)" >&2; exit 2 ;;
  esac
done

installed() {
  [ "$(dpkg-query -W -f='${db:Status-Status}' "$1" 2>/dev/null)" = "installed" ]
}

missing=()
for p in "${PKGS[@]}"; do installed "$p" || missing+=("$p"); done

if [ "${#missing[@]}" -eq 0 ]; then
  echo "install-system-deps.sh: all ${#PKGS[@]} packages present"
  exit 0
fi
if [ "$check_only" -eq 1 ]; then
  echo "install-system-deps.sh: missing: ${missing[*]}"
  exit 1
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "install-system-deps.sh: missing packages: ${missing[*]}" >&2
  echo "  run as root (CI does), or: sudo apt-get install --no-install-recommends ${missing[*]}" >&2
  exit 1
fi
echo "install-system-deps.sh: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
for p in "${missing[@]}"; do
  installed "$p" || { echo "install-system-deps.sh: $p did not install" >&2; exit 1; }
done
echo "install-system-deps.sh: done"
