#!/usr/bin/env bash
# Make sure SAPIEN (ManiSkill3's simulator) finds a Vulkan device.
#
# SAPIEN creates a Vulkan instance even when nothing is rendered. On a machine
# without a GPU that device is Mesa's software rasteriser (lavapipe), and SAPIEN
# rejects lavapipe older than 24; Debian 12's default mesa-vulkan-drivers is
# 22.3, so we take it from bookworm-backports.
#
# Usage: bash scripts/setup_vulkan.sh [PYTHON]   (PYTHON defaults to .venv/bin/python)
#
# Idempotent: when SAPIEN already finds a device it only runs the probe (about
# a second) and exits 0. Otherwise, as root on Debian 12, it installs the
# driver and exits 1 if that does not make a device appear. Elsewhere (not
# root, another system, no sapien) it cannot install anything: it prints what
# to install and exits 3, which `make setup` takes as "no simulator" and goes
# on (Wahba needs none; the ManiSkill tests skip). In CI (CI set and not
# false/0) that case exits 1 too, so a broken CI machine fails its setup.
#
# Exit status: 0 device found, 1 failed, 3 no device and none installable here.
set -euo pipefail

PY="${1:-.venv/bin/python}"
MIN_MESA_MAJOR=24
BACKPORTS_LIST=/etc/apt/sources.list.d/bookworm-backports.sources

# The probe is the exact call that fails inside ManiSkill's env.reset() when no
# usable driver is installed: "vk::createInstanceUnique: ErrorIncompatibleDriver".
probe() {
    timeout 120 "$PY" -W ignore -c \
        "import sapien; sapien.render.RenderSystem(sapien.Device('cpu'))" >/dev/null 2>&1
}

fail() {
    cat >&2 <<EOF
setup_vulkan: $1
SAPIEN/ManiSkill3 needs a Vulkan device even for headless CPU simulation.
Without a GPU, install Mesa's lavapipe driver, version >= ${MIN_MESA_MAJOR}, and the Vulkan loader:
  Debian 12: add bookworm-backports to apt sources, then
             apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1
  other distributions: mesa-vulkan-drivers (or mesa-vulkan-swrast) >= ${MIN_MESA_MAJOR} and libvulkan1
EOF
    exit 1
}

in_ci() {
    [[ -n "${CI:-}" && "${CI,,}" != "false" && "${CI}" != "0" ]]
}

# No device, and nothing this script can do about it here.
cannot_install() {
    if in_ci; then
        fail "$1 (CI is set, so a missing simulator is an error)"
    fi
    cat >&2 <<EOF
setup_vulkan: warning: $1.
SAPIEN (ManiSkill3's simulator) will not run, so the ManiSkill tasks are unavailable and the
tests marked 'sim' skip. The Wahba task and everything else work without it.
To enable the simulator, install Mesa's lavapipe Vulkan driver >= ${MIN_MESA_MAJOR} and the loader:
  Debian 12: as root, run: bash scripts/setup_vulkan.sh $PY
             (it adds bookworm-backports to the apt sources and runs
             apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1)
  other distributions: mesa-vulkan-drivers (or mesa-vulkan-swrast) >= ${MIN_MESA_MAJOR} and libvulkan1
EOF
    exit 3
}

if [[ ! -x "$PY" ]]; then
    echo "setup_vulkan: python interpreter '$PY' not found or not executable" >&2
    exit 1
fi
if ! "$PY" -c "import sapien" >/dev/null 2>&1; then
    cannot_install "'$PY' cannot import sapien; install the project's [sim] extra (pip install -e '.[sim]')"
fi

if probe; then
    echo "setup_vulkan: SAPIEN finds a Vulkan device; nothing to do"
    exit 0
fi

codename="$( (. /etc/os-release && echo "${VERSION_CODENAME:-}") 2>/dev/null || true)"
if [[ "$codename" != "bookworm" ]]; then
    cannot_install "SAPIEN finds no Vulkan device, and the automatic driver install supports Debian 12 (bookworm) only; this is '${codename:-unknown}'"
fi
if [[ "$(id -u)" != "0" ]]; then
    cannot_install "SAPIEN finds no Vulkan device, and installing the driver needs root"
fi

echo "setup_vulkan: SAPIEN finds no Vulkan device; installing Mesa lavapipe"
if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    cat >"$BACKPORTS_LIST" <<EOF
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
    echo "setup_vulkan: added $BACKPORTS_LIST"
fi

export DEBIAN_FRONTEND=noninteractive
apt-get update -q >/dev/null || fail "apt-get update failed"
apt-get install -y -q -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null \
    || fail "apt-get install of mesa-vulkan-drivers from bookworm-backports failed"

version="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)"
major="${version%%.*}"
major="${major#*:}"  # drop an epoch, if any
if [[ -z "$major" || ! "$major" =~ ^[0-9]+$ || "$major" -lt "$MIN_MESA_MAJOR" ]]; then
    fail "mesa-vulkan-drivers is '${version:-not installed}', need >= ${MIN_MESA_MAJOR}"
fi
echo "setup_vulkan: installed mesa-vulkan-drivers $version"

if ! probe; then
    fail "mesa-vulkan-drivers $version is installed but SAPIEN still finds no Vulkan device"
fi
echo "setup_vulkan: SAPIEN finds a Vulkan device"
