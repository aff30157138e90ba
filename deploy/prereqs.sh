#!/usr/bin/env bash
# Installs what evsbox needs on a fresh Debian 12 machine (a NUC or a development box).
# Idempotent: run it as often as you like; it says what it does and skips what is there.
# Run as root, or as a user with sudo.
#
#   - apt packages: pkg-config, clang, libclang-dev, libopencv-dev, libusb-1.0-0-dev,
#     fonts-dejavu-core (the labels of `evsbox eval --plot`)
#   - ONNX Runtime: the shared library from the PyPI wheel `onnxruntime`, in a venv under
#     $EVSBOX_PREFIX (default /opt/evsbox), linked as $EVSBOX_PREFIX/lib/libonnxruntime.so,
#     where the programs look for it (or set ORT_DYLIB_PATH).
set -euo pipefail

PREFIX="${EVSBOX_PREFIX:-/opt/evsbox}"
ORT_VERSION="${EVSBOX_ORT_VERSION:-1.32.0}"
APT_PACKAGES=(pkg-config clang libclang-dev libopencv-dev libusb-1.0-0-dev python3-venv fonts-dejavu-core)

say() { printf 'prereqs: %s\n' "$*"; }

if [ "$(id -u)" -eq 0 ]; then
  SUDO=()
elif command -v sudo >/dev/null 2>&1; then
  SUDO=(sudo)
else
  say "run this as root or install sudo" >&2
  exit 1
fi

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$pkg")
  fi
done
# python3-venv is a separate package on stock Debian but built in where Python comes from
# elsewhere (pyenv); only ask for it when venv really is missing.
if python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
  filtered=()
  for pkg in "${missing[@]}"; do [ "$pkg" = python3-venv ] || filtered+=("$pkg"); done
  missing=("${filtered[@]}")
fi
if [ ${#missing[@]} -gt 0 ]; then
  say "installing apt packages: ${missing[*]}"
  "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq
  "${SUDO[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
  say "apt packages present: ${APT_PACKAGES[*]}"
fi

VENV="$PREFIX/onnxruntime"
LINK="$PREFIX/lib/libonnxruntime.so"
installed_version=""
if [ -x "$VENV/bin/python" ]; then
  installed_version="$("$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("onnxruntime"))' 2>/dev/null || true)"
fi
if [ "$installed_version" != "$ORT_VERSION" ]; then
  say "installing ONNX Runtime $ORT_VERSION from PyPI into $VENV"
  "${SUDO[@]}" mkdir -p "$PREFIX/lib"
  "${SUDO[@]}" python3 -m venv "$VENV"
  "${SUDO[@]}" "$VENV/bin/pip" install --quiet --disable-pip-version-check "onnxruntime==$ORT_VERSION"
else
  say "ONNX Runtime $ORT_VERSION present in $VENV"
fi
lib="$(find "$VENV" -name 'libonnxruntime.so.*' -type f | sort | tail -n 1)"
if [ -z "$lib" ]; then
  say "the onnxruntime wheel holds no libonnxruntime.so.*; cannot continue" >&2
  exit 1
fi
if [ "$(readlink -f "$LINK" 2>/dev/null || true)" != "$(readlink -f "$lib")" ]; then
  say "linking $LINK -> $lib"
  "${SUDO[@]}" mkdir -p "$PREFIX/lib"
  "${SUDO[@]}" ln -sf "$lib" "$LINK"
else
  say "$LINK -> $lib"
fi
say "done"
