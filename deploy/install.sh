#!/usr/bin/env bash
# Installs evsbox on the box: the built binaries, one systemd unit per daemon (rendered from
# deploy/systemd/evsbox-daemon.service.in) and evsbox.target, the evsbox system user, its
# directories, the camera udev rules and the configuration; then enables evsbox.target.
#
#   sudo deploy/install.sh [--from target/release] [--bindir /usr/local/bin] [--start]
#   deploy/install.sh --destdir DIR [--bindir DIR2] [--from DIR3]   stage only (packaging,
#        tests): files go under DIR, nothing is started, no user is created.
#   --skip-binaries: the binaries already are in --bindir; only units, rules and config.
#
# Build first: cargo build --release --workspace --bins (or `make build`).
# An existing /etc/evsbox/evsbox.toml is never replaced. Undo with deploy/uninstall.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO="$(pwd)"
DAEMONS=(capture preprocess tracker depth mapserver optimizer gateway)
# Installed, not enabled: only a venue of several boxes runs the bridge (issue #25).
OPTIONAL=(bridge)
UNITS=("${DAEMONS[@]}" "${OPTIONAL[@]}")

FROM="$REPO/target/release"
BINDIR=/usr/local/bin
DESTDIR=""
START=0
ENABLE=1
BINARIES=1
say() { printf 'install: %s\n' "$*"; }
die() { printf 'install: error: %s\n' "$*" >&2; exit 1; }
usage() { sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
while [ $# -gt 0 ]; do
  case "$1" in
    --from) FROM="$2"; shift 2 ;;
    --bindir) BINDIR="$2"; shift 2 ;;
    --destdir) DESTDIR="$2"; shift 2 ;;
    --start) START=1; shift ;;
    --no-enable) ENABLE=0; shift ;;
    --skip-binaries) BINARIES=0; shift ;;
    -h|--help) usage 0 ;;
    *) printf 'install: unknown option %s\n' "$1" >&2; usage 2 ;;
  esac
done
[ "$BINARIES" -eq 1 ] || FROM="$BINDIR"
case "$BINDIR" in /*) ;; *) die "--bindir must be an absolute path (systemd units need one): $BINDIR" ;; esac
if [ -z "$DESTDIR" ] && [ "$(id -u)" -ne 0 ]; then
  die "run as root (sudo $0), or stage with --destdir DIR"
fi

for name in evsbox "${UNITS[@]/#/evsbox-}"; do
  [ -x "$FROM/$name" ] || die "$FROM/$name not found: build with \`cargo build --release --workspace --bins\` (or pass --from)"
done

SYSTEMD_DIR=/etc/systemd/system
SHARE=/usr/local/share/evsbox
MANIFEST="$SHARE/installed-files"
installed=()
put() { # put MODE SOURCE TARGET
  install -D -m "$1" "$2" "$DESTDIR$3"
  installed+=("$3")
}

# What each daemon does, and the lines only it needs (address families, devices).
role_of() {
  case "$1" in
    capture) echo "event and RGB cameras, trigger pairing" ;;
    preprocess) echo "event images and frame pairs" ;;
    tracker) echo "tracking of moving objects" ;;
    depth) echo "depth and dynamic features" ;;
    mapserver) echo "static and dynamic map" ;;
    optimizer) echo "phone localization" ;;
    gateway) echo "phone API on the LAN" ;;
    bridge) echo "the venue's other boxes over Zenoh" ;;
  esac
}
extra_of() {
  case "$1" in
    capture) printf '%s\n' \
      "# libusb watches hot-plug over netlink; V4L2 cameras belong to the video group." \
      "RestrictAddressFamilies=AF_UNIX AF_NETLINK" \
      "SupplementaryGroups=video" ;;
    gateway) printf '%s\n' \
      "# HTTP on the LAN and mDNS announcement (netlink lists the interfaces)." \
      "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK" \
      "# Bounded under abuse: a descriptor per open connection, and the memory the image" \
      "# limits allow (idle about 70 MiB; a refused image is never decoded). Past MemoryMax" \
      "# the kernel reclaims, then kills: systemd restarts the gateway, the box stays up." \
      "LimitNOFILE=4096" \
      "MemoryMax=512M" ;;
    bridge) printf '%s\n' \
      "# Zenoh over TCP/UDP to the other boxes, multicast scouting on the LAN." \
      "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK" ;;
    *) printf '%s\n' "RestrictAddressFamilies=AF_UNIX" ;;
  esac
}

if [ "$BINARIES" -eq 1 ]; then
  say "binaries from $FROM into $DESTDIR$BINDIR"
  for name in evsbox "${UNITS[@]/#/evsbox-}"; do
    put 0755 "$FROM/$name" "$BINDIR/$name"
  done
fi

say "systemd units into $DESTDIR$SYSTEMD_DIR"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
for daemon in "${UNITS[@]}"; do
  extra="$work/extra-$daemon"
  extra_of "$daemon" > "$extra"
  awk -v daemon="$daemon" -v role="$(role_of "$daemon")" -v bindir="$BINDIR" -v extra="$extra" '
    /^@EXTRA@$/ { while ((getline line < extra) > 0) print line; next }
    { gsub(/@DAEMON@/, daemon); gsub(/@ROLE@/, role); gsub(/@BINDIR@/, bindir); print }
  ' deploy/systemd/evsbox-daemon.service.in > "$work/evsbox-$daemon.service"
  put 0644 "$work/evsbox-$daemon.service" "$SYSTEMD_DIR/evsbox-$daemon.service"
done
put 0644 deploy/systemd/evsbox.target "$SYSTEMD_DIR/evsbox.target"
# The lifelong map's nightly refresh (a oneshot and its timer; issue #23).
sed "s|@BINDIR@|$BINDIR|g" deploy/systemd/evsbox-map-refresh.service.in > "$work/evsbox-map-refresh.service"
put 0644 "$work/evsbox-map-refresh.service" "$SYSTEMD_DIR/evsbox-map-refresh.service"
put 0644 deploy/systemd/evsbox-map-refresh.timer "$SYSTEMD_DIR/evsbox-map-refresh.timer"

say "user, directories and udev rules"
put 0644 deploy/sysusers/evsbox.conf /etc/sysusers.d/evsbox.conf
put 0644 deploy/tmpfiles/evsbox.conf /etc/tmpfiles.d/evsbox.conf
put 0644 deploy/udev/70-evsbox.rules /etc/udev/rules.d/70-evsbox.rules

say "configuration in $DESTDIR/etc/evsbox"
# iceoryx2's node and service files go to /run/evsbox (PrivateTmp hides /tmp per unit).
sed 's|^root-path = .*|root-path = "/run/evsbox/iceoryx2/"|' config/iceoryx2.toml > "$work/iceoryx2.toml"
grep -q '^root-path = "/run/evsbox/iceoryx2/"' "$work/iceoryx2.toml" || die "config/iceoryx2.toml has no root-path line to set"
put 0644 "$work/iceoryx2.toml" /etc/evsbox/iceoryx2.toml
put 0644 config/evsbox.toml "$SHARE/evsbox.defaults.toml"
put 0644 README.md /usr/local/share/doc/evsbox/README.md
if [ -e "$DESTDIR/etc/evsbox/evsbox.toml" ]; then
  say "keeping the existing /etc/evsbox/evsbox.toml"
else
  cat > "$work/evsbox.toml" <<EOF
# evsbox on this box. Only the keys that differ from the defaults are needed here; the
# defaults, with every key explained, are in $SHARE/evsbox.defaults.toml.
[runtime]
iceoryx2_config = "/etc/evsbox/iceoryx2.toml"

[capture]
# event_source = "usb"
# rgb_source = "u3v"

[mapserver]
# static_map = "/var/lib/evsbox/venue.evsmap"
EOF
  install -D -m 0644 "$work/evsbox.toml" "$DESTDIR/etc/evsbox/evsbox.toml"
fi

printf '%s\n' "${installed[@]}" > "$work/manifest"
install -D -m 0644 "$work/manifest" "$DESTDIR$MANIFEST"

if [ -n "$DESTDIR" ]; then
  say "staged under $DESTDIR (nothing enabled; on the box, \`evsbox tls init --dir /var/lib/evsbox/tls\` makes the phone API's certificate)"
  exit 0
fi
systemd-sysusers /etc/sysusers.d/evsbox.conf
systemd-tmpfiles --create /etc/tmpfiles.d/evsbox.conf
# The phone API's per-box certificate under a local CA (kept when it exists: phones enrolled
# with its fingerprint or its CA keep working).
if [ ! -e /var/lib/evsbox/tls/box.pem ]; then
  "$BINDIR/evsbox" tls init --dir /var/lib/evsbox/tls
  chown -R evsbox:evsbox /var/lib/evsbox/tls
fi
say "phone API certificate: $("$BINDIR/evsbox" tls show --dir /var/lib/evsbox/tls)"
if command -v udevadm >/dev/null; then
  udevadm control --reload || true
  udevadm trigger --subsystem-match=usb || true
fi
systemctl daemon-reload
if [ "$ENABLE" -eq 1 ]; then
  systemctl enable evsbox.target "${DAEMONS[@]/#/evsbox-}" evsbox-map-refresh.timer
fi
if [ "$START" -eq 1 ]; then
  systemctl start evsbox.target
fi
say "done: systemctl status 'evsbox-*'; sudo -u evsbox $BINDIR/evsbox status"
say "several boxes in one venue: set [bridge] venue and box, then systemctl enable --now evsbox-bridge"
