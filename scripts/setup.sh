#!/usr/bin/env bash
# Install everything surfkf needs on a fresh Debian machine: the system library open3d loads at
# import (libusb-1.0-0) and the Python package with its test extras. Safe to run repeatedly.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

need_libusb() { ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; }
if need_libusb; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing libusb-1.0-0 (open3d needs it at import)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "[setup] ERROR: open3d needs the system library libusb-1.0-0, which is missing." >&2
    echo "[setup]        Install it as root:  apt-get install libusb-1.0-0" >&2
    exit 1
  fi
fi

# The installed surfkf must be this checkout (an editable install of another clone would test other code).
here=$(cd surfkf && pwd -P)
installed=$("$PY" -I -c "import os, surfkf; print(os.path.realpath(os.path.dirname(surfkf.__file__)))" 2>/dev/null || true)
if ! "$PY" -c "import surfkf, open3d, pyamg, trimesh, numba, pytest, matplotlib" >/dev/null 2>&1 \
   || [ "$installed" != "$here" ] || [ "${SURFKF_REINSTALL:-0}" = 1 ]; then
  echo "[setup] installing surfkf and its Python dependencies"
  "$PY" -m pip install -q --disable-pip-version-check -e ".[test,plot]"
fi
"$PY" -c "import open3d" >/dev/null 2>&1 || { echo "[setup] ERROR: open3d does not import" >&2; exit 1; }

# Optional: exact posterior variances by sparse selected inversion (PyPI 'selinv', built from
# source against Debian's LAPACK with gfortran). Without it surfkf falls back to multigrid
# sampling estimates, with their error stated.
if ! "$PY" -c "import selinv" >/dev/null 2>&1 && [ "${SURFKF_NO_SELINV:-0}" != 1 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing the build tools for selinv (exact variances)"
    (apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
        gfortran g++ cmake liblapack-dev libblas-dev >/dev/null) || echo "[setup] warning: build tools unavailable"
  fi
  "$PY" -m pip install -q --disable-pip-version-check "selinv==1.0.2" \
    || echo "[setup] warning: selinv did not install; variances use the multigrid sampling estimate"
fi
