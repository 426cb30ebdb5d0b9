#!/usr/bin/env bash
# Sets up a fresh Debian machine for POLO: the Debian packages the project needs (UHD's Python API,
# the MSP430 device headers and mspdebug, gcc for the firmware core's host build), then a virtual environment in
# .venv made from Debian's own Python. Of Debian's Python packages the venv sees only `uhd` (python3-uhd, which
# pip cannot install), through a .pth file naming a folder that holds nothing else: every other package comes
# from pip, so Debian's copies (an older matplotlib's mpl_toolkits, ...) cannot shadow them.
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
if [ -f .venv/pyvenv.cfg ] && grep -q "include-system-site-packages = true" .venv/pyvenv.cfg; then
    # A venv from before: it saw every Debian package. Close it to them and let pip fill what they provided.
    sed -i "s/include-system-site-packages = true/include-system-site-packages = false/" .venv/pyvenv.cfg
    rm -f "$stamp"
fi
if [ ! -x .venv/bin/python ]; then
    /usr/bin/python3 -m venv .venv
fi
uhd_pkg=$(/usr/bin/python3 -c "import os, uhd; print(os.path.dirname(uhd.__file__))")
mkdir -p .venv/debian-uhd
ln -sfn "$uhd_pkg" .venv/debian-uhd/uhd
site=$(.venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
echo "$(pwd)/.venv/debian-uhd" > "$site/debian-uhd.pth"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[dev]"
    touch "$stamp"
fi
# Compile the receiver's numba kernels into their on-disk cache now (about a minute of CPU after a fresh clone,
# a few seconds when cached), so that the first `polo demo` or live run does not spend it before its first fix.
.venv/bin/python -c "from polo.sdr.receiver import Receiver; Receiver().warm_up()"
