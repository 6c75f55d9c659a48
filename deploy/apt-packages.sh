#!/usr/bin/env bash
# The system packages of deploy/apt-packages.txt: which are missing, and installing them.
#   deploy/apt-packages.sh list      all packages, one per line
#   deploy/apt-packages.sh missing   the ones dpkg does not have installed (exit 0 either way)
#   deploy/apt-packages.sh install   apt-get install the missing ones (root)
#   deploy/apt-packages.sh hint      as root off CI: one line naming what is missing and the fix
set -euo pipefail
list="$(dirname "$0")/apt-packages.txt"
pkgs() { sed -e 's/#.*//' "$list" | awk 'NF {print $1}'; }
missing() {
  command -v dpkg >/dev/null || return 0   # not a Debian system: nothing we can check
  # `dpkg -s` succeeds for a removed package whose config files remain: ask for the installed status
  for p in $(pkgs); do
    [ "$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null)" = "install ok installed" ] || echo "$p"
  done
}
case "${1:-}" in
  list) pkgs ;;
  missing) missing ;;
  install)
    need=$(missing | tr '\n' ' ')
    if [ -n "${need// /}" ]; then
      echo "installing system packages: $need"
      apt-get update -qq
      # shellcheck disable=SC2086
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $need
    fi ;;
  hint)
    [ "$(id -u)" = 0 ] || exit 0
    need=$(missing | tr '\n' ' ')
    if [ -n "${need// /}" ]; then
      echo "missing system packages: ${need% }; the tests that need them will skip. Fix: apt-get install -y ${need% }" >&2
    fi ;;
  *) echo "usage: $0 list|missing|install|hint" >&2; exit 2 ;;
esac
