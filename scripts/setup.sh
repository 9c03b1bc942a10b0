#!/usr/bin/env bash
# Idempotent set-up of drs-scan on a fresh machine: system libraries for headless MuJoCo
# rendering, a virtual environment in .venv, the CPU build of torch, and the project itself.
# Re-running is cheap: the install is skipped while pyproject.toml is unchanged.
# `--browser` also installs Debian's headless-capable Chromium and its driver for the console's
# browser tests (`make test` asks for it; `make demo` does not need a browser).
set -euo pipefail
cd "$(dirname "$0")/.."

# pocl-opencl-icd, ocl-icd-libopencl1: the OpenCL CPU runtime of the Monte Carlo (pmcxcl) that builds
# and tests the spectrometer's reflectance table (services/spectro/mc_build.py).
APT_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 iproute2 procps
              pocl-opencl-icd ocl-icd-libopencl1 ocl-icd-opencl-dev libusb-1.0-0)
if [ "${1:-}" = "--browser" ]; then
  APT_PACKAGES+=(chromium chromium-driver)
fi
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "setup: installing system packages: ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: please install: sudo apt-get install ${missing[*]}" >&2
    exit 1
  fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
stamp=".venv/.drs-installed-$(sha256sum pyproject.toml | cut -c1-16)"
if [ ! -f "$stamp" ]; then
  echo "setup: installing python packages (torch CPU build first, then drs-scan)"
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first and pinned: an unpinned torch would pull a multi-GB CUDA build.
  .venv/bin/python -m pip install -q torch==2.13.0
  .venv/bin/python -m pip install -q -e ".[dev]"
  rm -f .venv/.drs-installed-*
  touch "$stamp"
fi
echo "setup: ready ($(.venv/bin/python -c 'import sys; print(sys.version.split()[0])'))"
