#!/usr/bin/env bash
# Installs what the test suite needs beyond deploy/prereqs.sh: a Python venv with the
# independent event decoders and COLMAP's own model reader/writer (pycolmap) that the tests
# compare evsbox against, and the ONNX builder that makes the contract test models
# (tests/models/contract_models.py), and Debian's chromium for the operator page's browser
# test, and libfaketime for the clock-offset test. PyPI, pinned. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.evsbox/pyenv
PACKAGES=(numpy==2.4.6 expelliarmus==1.1.12 evt3==0.4.1 evlib==0.13.2 faery==0.7.1 pycolmap==4.2.1 onnx==1.23.2 opencv-python-headless==4.10.0.84)
say() { printf 'test-prereqs: %s\n' "$*"; }
# systemd-analyze checks the units in deploy/ (tests/systemd_units_install_and_verify_e2e.rs).
if ! command -v systemd-analyze >/dev/null; then
  SUDO=(); [ "$(id -u)" -ne 0 ] && SUDO=(sudo)
  say "installing systemd (for systemd-analyze)"
  "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends systemd
fi
# libfaketime runs one box's bridge with its wall clock off (tests/multi_box_venue_e2e.rs:
# a box whose time sync failed has its features refused).
if ! ls /usr/lib/*-linux-gnu/faketime/libfaketimeMT.so.1 >/dev/null 2>&1; then
  SUDO=(); [ "$(id -u)" -ne 0 ] && SUDO=(sudo)
  say "installing faketime (libfaketime, for the clock-offset test)"
  if ! "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends faketime >/dev/null; then
    "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq
    "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends faketime >/dev/null
  fi
fi
# A real browser for the operator page's test (tests/demo_configuration_runs_healthy_e2e.rs):
# Debian's chromium, run headless over the DevTools protocol.
if ! command -v chromium >/dev/null; then
  SUDO=(); [ "$(id -u)" -ne 0 ] && SUDO=(sudo)
  say "installing chromium (headless, for the operator page's browser test)"
  if ! "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null; then
    "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq
    "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null
  fi
fi
# Real chessboard photos for the calibration test (OpenCV's left01..14.jpg, 9×6 inner
# corners), from the Debian package opencv-doc, unpacked here without installing it.
SAMPLES=.evsbox/opencv-samples
if [ ! -f "$SAMPLES/left14.jpg" ]; then
  say "fetching OpenCV's chessboard photos (Debian opencv-doc) into $SAMPLES"
  work="$(mktemp -d)"
  SUDO=(); [ "$(id -u)" -ne 0 ] && SUDO=(sudo)
  if ! (cd "$work" && apt-get download opencv-doc >/dev/null 2>&1); then
    "${SUDO[@]}" apt-get update -qq
    (cd "$work" && apt-get download opencv-doc >/dev/null 2>&1) || { say "apt-get download opencv-doc failed"; exit 1; }
  fi
  dpkg-deb -x "$work"/opencv-doc_*.deb "$work/root"
  mkdir -p "$SAMPLES"
  cp "$work"/root/usr/share/doc/opencv-doc/examples/data/left[0-9][0-9].jpg "$SAMPLES/"
  rm -rf "$work"
fi
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c 'import numpy, expelliarmus, evt3, evlib, faery, pycolmap, onnx, cv2' 2>/dev/null; then
  say "independent decoders present in $VENV"
  exit 0
fi
say "installing ${PACKAGES[*]} into $VENV"
python3 -m venv "$VENV"
"$VENV/bin/pip" install --quiet --disable-pip-version-check "${PACKAGES[@]}"
say "done"
