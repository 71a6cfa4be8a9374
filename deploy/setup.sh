#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian machine with Python 3.11:
# a virtual environment in .venv, the system libraries open3d and the tests
# need, and the project installed in editable mode. Re-running it does
# nothing once .venv is up to date with pyproject.toml and setup.py.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null || PY=python3

# System packages: libusb for open3d; systemd (systemd-analyze), openssl and
# iproute2 for the deployment tests.
need=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
command -v systemd-analyze >/dev/null || need+=(systemd)
command -v openssl >/dev/null || need+=(openssl)
command -v ip >/dev/null || need+=(iproute2)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing ${need[*]} with apt-get" >&2
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "setup: please install these Debian packages first (as root): apt-get install -y ${need[*]}" >&2
    case " ${need[*]} " in *" libusb-1.0-0 "*) exit 1 ;; esac
  fi
fi

stamp=".venv/.decompgrind-setup"
want="$(cat pyproject.toml setup.py | sha256sum | cut -c1-16)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x .venv/bin/decompgrind ]; then
  exit 0
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
pip=(.venv/bin/python -m pip install -q --disable-pip-version-check)
# torch: the CPU build where there is no NVIDIA GPU (an unpinned torch pulls
# a multi-GB CUDA build); any CUDA build where there is one.
if command -v nvidia-smi >/dev/null && nvidia-smi >/dev/null 2>&1; then
  "${pip[@]}" torch
else
  "${pip[@]}" torch==2.13.0
fi
"${pip[@]}" -e ".[test]"
echo "$want" > "$stamp"
echo "setup: .venv ready" >&2
