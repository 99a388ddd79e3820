#!/usr/bin/env bash
# Create the project venv and install the pinned stack (requirements.lock) + the project.
set -euo pipefail
PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv}
ver=$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$ver" != "3.11" ]; then
  echo "setup: Python 3.11 is required, $PYTHON is $ver" >&2; exit 1
fi
# System packages (netem: ethtool for offloads, libnetfilter-queue-dev + gcc to build the
# pinned netfilterqueue binding). Installed only when root and missing.
apt_need=()
for pkg in ethtool libnetfilter-queue-dev gcc iproute2 iptables; do
  dpkg -s "$pkg" >/dev/null 2>&1 || apt_need+=("$pkg")
done
if [ ${#apt_need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: apt-get install ${apt_need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${apt_need[@]}"
  else
    echo "setup: missing system packages (need root to install): ${apt_need[*]}" >&2
  fi
fi
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
echo "setup: installing pinned packages from requirements.lock (first time: ~1 min)"
"$VENV/bin/pip" install -q -r requirements.lock
"$VENV/bin/pip" install -q --no-deps --no-build-isolation -e .
echo "setup: done ($("$VENV/bin/python" --version))"
