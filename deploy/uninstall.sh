#!/usr/bin/env bash
# Removes what deploy/install.sh installed: stops and disables evsbox.target and its daemons,
# removes the files listed in the install manifest. The box's state (/var/lib/evsbox: maps,
# calibration, tokens, recordings) and /etc/evsbox/evsbox.toml stay unless --purge.
#
#   sudo deploy/uninstall.sh [--purge]
#   deploy/uninstall.sh --destdir DIR      undo a staged install
set -euo pipefail
DAEMONS=(capture preprocess tracker depth mapserver optimizer gateway)
DESTDIR=""
PURGE=0
say() { printf 'uninstall: %s\n' "$*"; }
while [ $# -gt 0 ]; do
  case "$1" in
    --destdir) DESTDIR="$2"; shift 2 ;;
    --purge) PURGE=1; shift ;;
    -h|--help) sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) printf 'uninstall: unknown option %s\n' "$1" >&2; exit 2 ;;
  esac
done
if [ -z "$DESTDIR" ] && [ "$(id -u)" -ne 0 ]; then
  printf 'uninstall: error: run as root (sudo %s), or --destdir DIR\n' "$0" >&2
  exit 1
fi
MANIFEST="$DESTDIR/usr/local/share/evsbox/installed-files"
if [ -z "$DESTDIR" ] && command -v systemctl >/dev/null; then
  systemctl disable --now evsbox.target "${DAEMONS[@]/#/evsbox-}" 2>/dev/null || true
fi
if [ -f "$MANIFEST" ]; then
  while IFS= read -r path; do
    [ -n "$path" ] && rm -f "$DESTDIR$path"
  done < "$MANIFEST"
  rm -f "$MANIFEST"
  say "removed the installed files"
else
  say "no install manifest at $MANIFEST: nothing to remove"
fi
if [ "$PURGE" -eq 1 ]; then
  rm -rf "$DESTDIR/var/lib/evsbox" "$DESTDIR/etc/evsbox" "$DESTDIR/run/evsbox"
  if [ -z "$DESTDIR" ] && id evsbox >/dev/null 2>&1; then
    userdel evsbox 2>/dev/null || true
  fi
  say "purged state, configuration and the evsbox user"
fi
if [ -z "$DESTDIR" ]; then
  systemctl daemon-reload 2>/dev/null || true
  udevadm control --reload 2>/dev/null || true
fi
say "done"
