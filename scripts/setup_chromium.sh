#!/usr/bin/env bash
# Make sure a Chromium binary is there for the dashboard's real-browser test.
#
# tests/test_dashboard.py opens rerun's web viewer in headless Chromium, driven
# by Playwright (the project's [dev] extra) with executable_path pointing at
# Debian's `chromium` package, so Playwright's own browser download is never
# needed.
#
# Usage: bash scripts/setup_chromium.sh
#
# Idempotent: when `chromium` is on PATH it exits 0 at once. Otherwise, as root
# on Debian, it installs the `chromium` package and exits 1 if that fails.
# Elsewhere (not root, not Debian) it cannot install anything: it prints what to
# install and exits 3, which `make setup` takes as "no browser" and goes on (the
# browser test skips). In CI (CI set and not false/0) that case exits 1 too.
#
# Exit status: 0 chromium found, 1 failed, 3 none and none installable here.
set -euo pipefail

fail() {
    echo "setup_chromium: $1" >&2
    exit 1
}

in_ci() {
    [[ -n "${CI:-}" && "${CI,,}" != "false" && "${CI}" != "0" ]]
}

cannot_install() {
    if in_ci; then
        fail "$1 (CI is set, so a missing browser is an error)"
    fi
    cat >&2 <<EOF
setup_chromium: warning: $1.
The dashboard's real-browser test (tests/test_dashboard.py) skips without Chromium; everything
else works. To enable it, install Chromium:
  Debian/Ubuntu: as root, run: bash scripts/setup_chromium.sh (apt-get install -y chromium)
  elsewhere: install Chromium so that 'chromium' is on PATH
EOF
    exit 3
}

if command -v chromium >/dev/null 2>&1; then
    echo "setup_chromium: $(command -v chromium) is there; nothing to do"
    exit 0
fi
if ! command -v apt-get >/dev/null 2>&1 || [[ ! -f /etc/debian_version ]]; then
    cannot_install "no chromium on PATH, and the automatic install supports Debian only"
fi
if [[ "$(id -u)" != "0" ]]; then
    cannot_install "no chromium on PATH, and installing it needs root"
fi

echo "setup_chromium: installing Debian's chromium package"
export DEBIAN_FRONTEND=noninteractive
apt-get update -q >/dev/null || fail "apt-get update failed"
apt-get install -y -q chromium >/dev/null || fail "apt-get install chromium failed"
command -v chromium >/dev/null 2>&1 || fail "chromium is installed but not on PATH"
echo "setup_chromium: installed $(chromium --version 2>/dev/null || echo chromium)"
