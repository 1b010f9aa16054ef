#!/usr/bin/env bash
# System libraries the Python packages need but pip cannot install.
# open3d links libusb-1.0 (Debian/Ubuntu package libusb-1.0-0). Installs it with apt-get when run as
# root; otherwise says exactly what to run. Python >= 3.11 with venv is checked too.
set -euo pipefail

python=${PYTHON:-python3}
if ! command -v "$python" >/dev/null 2>&1; then
  echo "scanfuse set-up: $python not found. Install Python >= 3.11: sudo apt-get install python3 python3-venv" >&2
  exit 1
fi
if ! "$python" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)'; then
  echo "scanfuse set-up: $("$python" --version 2>&1) is too old; scanfuse needs Python >= 3.11 (set PYTHON=python3.11 or newer)." >&2
  exit 1
fi
if ! "$python" -c 'import venv, ensurepip' >/dev/null 2>&1; then
  pkg="python3-venv"
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "scanfuse set-up: installing $pkg with apt-get"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$pkg" >/dev/null
  else
    echo "scanfuse set-up: Python's venv module is missing. Run: sudo apt-get install $pkg" >&2
    exit 1
  fi
fi

# grep reads all of ldconfig's output (not -q): with pipefail, grep -q quitting early makes ldconfig die of
# SIGPIPE and the pipeline fail, so a present library was reported missing now and then
have_libusb() { ldconfig -p 2>/dev/null | grep 'libusb-1\.0\.so\.0' >/dev/null; }
if ! have_libusb; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "scanfuse set-up: installing libusb-1.0-0 (needed by open3d) with apt-get"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "scanfuse set-up: open3d needs the system library libusb-1.0." >&2
    echo "  Run: sudo apt-get install libusb-1.0-0" >&2
    exit 1
  fi
  have_libusb || { echo "scanfuse set-up: libusb-1.0 still not found after installing libusb-1.0-0" >&2; exit 1; }
fi

# open3d's library also links GL/EGL/X11 and libudev (even for ICP alone); numba's OpenMP threading layer
# needs libgomp (without it two sessions running parallel kernels at once abort the process). Present on
# most desktops, missing on minimal images: the same treatment as libusb.
missing=()
for pair in libGL.so.1:libgl1 libEGL.so.1:libegl1 libX11.so.6:libx11-6 libudev.so.1:libudev1 libgomp.so.1:libgomp1; do
  ldconfig -p 2>/dev/null | grep "${pair%%:*}" >/dev/null || missing+=("${pair##*:}")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "scanfuse set-up: installing ${missing[*]} (needed by open3d and numba) with apt-get"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "scanfuse set-up: open3d and numba need system libraries that are missing." >&2
    echo "  Run: sudo apt-get install ${missing[*]}" >&2
    exit 1
  fi
fi

# The browser tests (`make test`) drive Debian's chromium headless with Playwright; Playwright's own browser
# download does not work without internet. Only with --browser (make test), not for make run.
if [ "${1:-}" = "--browser" ]; then
  if [ -n "${SCANFUSE_CHROMIUM:-}" ]; then
    [ -x "$SCANFUSE_CHROMIUM" ] || { echo "scanfuse set-up: SCANFUSE_CHROMIUM=$SCANFUSE_CHROMIUM is not executable" >&2; exit 1; }
  elif ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
      echo "scanfuse set-up: installing chromium (for the browser tests) with apt-get"
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null
    else
      echo "scanfuse set-up: the browser tests need Chromium." >&2
      echo "  Debian: sudo apt-get install chromium" >&2
      echo "  elsewhere (e.g. Ubuntu, where chromium is a snap): set SCANFUSE_CHROMIUM to a Chromium or Chrome binary" >&2
      exit 1
    fi
  fi
  # strace: the durability protocol test watches a real server's write, fsync, rename and reply order with it
  if ! command -v strace >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
      echo "scanfuse set-up: installing strace (for the durability protocol test) with apt-get"
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq strace >/dev/null
    else
      echo "scanfuse set-up: the durability protocol test needs strace (it is skipped without). Debian: sudo apt-get install strace" >&2
    fi
  fi
fi
