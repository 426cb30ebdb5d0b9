#!/usr/bin/env bash
# Sets up a fresh Debian machine for POLO: the Debian packages the project needs (UHD's Python API,
# the MSP430 device headers and mspdebug, gcc for the firmware core's host build), then a virtual environment in .venv made from Debian's own
# Python with system site-packages, so that `import uhd` from python3-uhd works inside it.
set -euo pipefail
cd "$(dirname "$0")/.."

debs=(python3-venv python3-dev gcc python3-uhd msp430mcu mspdebug)
missing=()
for p in "${debs[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "bootstrap: installing Debian packages: ${missing[*]}"
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}"
fi

stamp=.venv/.polo-installed
if [ ! -x .venv/bin/python ]; then
    /usr/bin/python3 -m venv --system-site-packages .venv
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[dev]"
    touch "$stamp"
fi
