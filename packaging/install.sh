#!/usr/bin/env bash
# Install lvmd as a service: a virtual environment, the systemd units, the udev rules, the lvmd
# user, /etc/lvmd. docs/operations.md walks through it.
#
#   sudo packaging/install.sh                      # into /opt/lvmd, units into /etc/systemd/system
#   packaging/install.sh --root /tmp/stage --lvmd /path/to/lvmd   # stage the files only (no venv,
#                                                  # no systemctl/udevadm/sysusers): for packagers and tests
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
root=/ prefix=/opt/lvmd lvmd="" 
usage() { sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
while [ $# -gt 0 ]; do
  case "$1" in
    --root) root="$2"; shift 2 ;;
    --prefix) prefix="$2"; shift 2 ;;
    --lvmd) lvmd="$2"; shift 2 ;;
    -h|--help) usage 0 ;;
    *) echo "install.sh: unknown argument $1" >&2; usage 2 ;;
  esac
done
staging=0; [ "$root" != "/" ] && staging=1
dest() { echo "${root%/}$1"; }

if [ -z "$lvmd" ]; then
  [ "$staging" = 1 ] && { echo "install.sh: --root needs --lvmd PATH (no virtual environment is made)" >&2; exit 2; }
  echo "install.sh: virtual environment in $prefix/venv"
  python3 -m venv "$prefix/venv"
  "$prefix/venv/bin/pip" install -q "$here"
  lvmd="$prefix/venv/bin/lvmd"
fi
docs="$prefix/share/doc"
mkdir -p "$(dest "$docs")" && cp "$here"/docs/*.md "$(dest "$docs")/"

render() {  # template -> installed file, with the lvmd command and the docs path filled in
  mkdir -p "$(dirname "$2")"
  sed -e "s|@LVMD@|$lvmd|g" -e "s|@DOCS@|$docs|g" "$1" > "$2"
  echo "install.sh: $2"
}
for u in "$here"/packaging/systemd/*.service; do render "$u" "$(dest /etc/systemd/system)/$(basename "$u")"; done
render "$here/packaging/udev/70-lvmd.rules" "$(dest /etc/udev/rules.d)/70-lvmd.rules"
render "$here/packaging/sysusers.d/lvmd.conf" "$(dest /usr/lib/sysusers.d)/lvmd.conf"
render "$here/packaging/networkd/80-lvmd-can.network" "$(dest /etc/systemd/network)/80-lvmd-can.network"
mkdir -p "$(dest /etc/lvmd)"
chmod 0750 "$(dest /etc/lvmd)"

if [ "$staging" = 1 ]; then exit 0; fi
if command -v systemd-sysusers >/dev/null; then systemd-sysusers; else
  id lvmd >/dev/null 2>&1 || useradd --system --home-dir /var/lib/lvmd --shell /usr/sbin/nologin lvmd
  usermod -a -G dialout lvmd
fi
chgrp lvmd /etc/lvmd
command -v udevadm >/dev/null && { udevadm control --reload; udevadm trigger --subsystem-match=tty --subsystem-match=hidraw --subsystem-match=usb; }
command -v systemctl >/dev/null && systemctl daemon-reload
cat <<MSG
install.sh: done. Next (docs/operations.md, "From install to a measuring site"):
  put the site file in /etc/lvmd/SITE.toml (and /etc/lvmd/SITE.env for this node's role), then
  systemctl enable --now lvmd@SITE       # and lvmd-router on the router host
  journalctl -u lvmd@SITE -f             # or: journalctl LVMD_SITE=SITE LVMD_DEVICE=cricket-A
MSG
