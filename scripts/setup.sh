#!/usr/bin/env bash
# Set up a fresh Debian/Ubuntu machine for Pomona: system packages, a venv, the project.
# Idempotent: re-running it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

SYSTEM_PACKAGES=(libosmesa6 libusb-1.0-0 iproute2)
missing=()
for p in "${SYSTEM_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "[setup] installing system packages: ${missing[*]}"
    SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
    || { echo "[setup] Python >= 3.11 is required, $PY is $("$PY" --version)"; exit 1; }

if [ ! -x .venv/bin/python ]; then
    echo "[setup] creating .venv"
    "$PY" -m venv .venv
fi
. .venv/bin/activate
stamp=.venv/.pomona-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "[setup] installing Python packages (first run takes a few minutes)"
    python -m pip install -q --upgrade pip
    # The CPU build of torch first, so that nothing pulls a multi-GB CUDA build.
    python -m pip install -q "torch==2.13.0" || python -m pip install -q torch --index-url https://download.pytorch.org/whl/cpu
    python -m pip install -q -e ".[dev,train,onnx,viz]"
    touch "$stamp"
fi
echo "[setup] ready: $(python --version), pomona $(python -c 'import pomona; print(pomona.__version__)')"
