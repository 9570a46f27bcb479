#!/usr/bin/env bash
# Installs everything mobilevla needs on a fresh Debian machine (root, Python 3.11, no GPU):
# Debian packages for headless MuJoCo rendering (Mesa EGL), for the Unitree SDK's DDS
# (cyclonedds) and headless Chromium (the episode browser's test opens its pages), then the
# Python package with its test extras (Ray included: the executor's tests start a local Ray
# cluster). Idempotent and quiet on reruns.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
APT_PKGS="libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 cyclonedds-dev cyclonedds-tools chromium"

missing=""
for p in $APT_PKGS; do
  dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"
done
if [ -n "$missing" ]; then
  echo "[bootstrap] apt-get install$missing"
  export DEBIAN_FRONTEND=noninteractive
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends $missing >/dev/null
fi

# cyclonedds==0.10.2 (the Unitree SDK's DDS) builds against Debian's cyclonedds-dev when
# CYCLONEDDS_HOME points at a folder whose include/lib/bin link to the system's.
CYCLONEDDS_HOME=${CYCLONEDDS_HOME:-/opt/cyclonedds-debian}
if [ ! -e "$CYCLONEDDS_HOME/lib" ]; then
  mkdir -p "$CYCLONEDDS_HOME"
  ln -sfn /usr/include "$CYCLONEDDS_HOME/include"
  ln -sfn "/usr/lib/$(uname -m)-linux-gnu" "$CYCLONEDDS_HOME/lib"
  ln -sfn /usr/bin "$CYCLONEDDS_HOME/bin"
fi
export CYCLONEDDS_HOME

stamp=.bootstrap-stamp
want="$(sha256sum pyproject.toml scripts/bootstrap.sh | sha256sum | cut -c1-16)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ] || ! $PY -c "import mobilevla, torch, mujoco" 2>/dev/null; then
  echo "[bootstrap] pip install (torch CPU build pinned, then mobilevla[dev,robot,distributed])"
  $PY -m pip install -q --disable-pip-version-check "torch==2.13.0"
  $PY -m pip install -q --disable-pip-version-check -e ".[dev,robot,distributed]"
  echo "$want" > "$stamp"
fi
