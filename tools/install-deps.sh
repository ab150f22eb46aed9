#!/usr/bin/env bash
# Installs the system packages that optional parts of citydiff need (Debian/Ubuntu).
# The default build needs cargo and a C compiler (gcc, for the mimalloc allocator); the rest
# is for `--features proj` (PROJ built from source). Safe to run again: it installs only what
# is missing.
set -euo pipefail
need=()
for pkg in gcc cmake g++ pkg-config libsqlite3-dev sqlite3; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; else SUDO=; fi
  echo "install-deps: installing ${need[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}"
fi
