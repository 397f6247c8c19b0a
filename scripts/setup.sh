#!/usr/bin/env bash
# One-time set-up on a fresh machine: EGL/Mesa apt packages if missing, a virtualenv in the repo, Sweet Home 3D's jar,
# torch==2.13.0 first (the CPU build on local disk; an unpinned torch would pull a multi-GB CUDA build),
# then the project in editable mode. Re-running is cheap: it stops at the stamp unless pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=.venv
STAMP="$VENV/.installed-$(sha256sum pyproject.toml | cut -c1-16)"
[ -f "$STAMP" ] && exit 0

APT_PKGS="libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"
missing=""
for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  echo "installing apt packages:$missing" >&2
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends $missing
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"

# Sweet Home 3D's jar (its furniture and texture catalog, built-in materials, example homes) for .sh3d scenes:
# Debian's package unpacked into the virtualenv, without the Java runtime it depends on.
SH3D="$VENV/share/sweethome3d"
if [ ! -f /usr/share/sweethome3d/sweethome3d.jar ] && [ ! -f "$SH3D/usr/share/sweethome3d/sweethome3d.jar" ]; then
  echo "unpacking Debian's sweethome3d into $SH3D" >&2
  tmp=$(mktemp -d)
  (cd "$tmp" && apt-get download -q sweethome3d 2>/dev/null) || { SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"; $SUDO apt-get update -q && (cd "$tmp" && apt-get download -q sweethome3d); }
  mkdir -p "$SH3D" && dpkg-deb -x "$tmp"/sweethome3d_*.deb "$SH3D"
  rm -rf "$tmp"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q torch==2.13.0
"$VENV/bin/python" -m pip install -q -e '.[dev]'
rm -f "$VENV"/.installed-*
touch "$STAMP"
echo "set-up done: $VENV" >&2
