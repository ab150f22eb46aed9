#!/usr/bin/env bash
# Installs COLMAP (Debian/Ubuntu package `colmap`; Debian 12 ships 3.8, CPU only) for
# `citydiff reconstruct` and tests/reconstruct.rs. Safe to run again: does nothing when a
# `colmap` binary is already on PATH (or $CITYDIFF_COLMAP names one).
# Exits 0 even when the install fails, after saying so: the COLMAP test then prints
# "SKIPPED: colmap not installed" (set CITYDIFF_REQUIRE_COLMAP=1 to make that a failure).
set -uo pipefail

if [ -n "${CITYDIFF_COLMAP:-}" ] && [ -x "${CITYDIFF_COLMAP}" ]; then
  echo "install-colmap: using \$CITYDIFF_COLMAP=${CITYDIFF_COLMAP}"
  exit 0
fi
if command -v colmap >/dev/null 2>&1; then
  echo "install-colmap: $(command -v colmap) already installed"
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "install-colmap: no apt-get here; install COLMAP 3.8 by hand (https://colmap.github.io/install.html)" >&2
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then SUDO=sudo; else SUDO=; fi
echo "install-colmap: installing the colmap package"
if $SUDO apt-get update -qq &&
   DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq colmap; then
  QT_QPA_PLATFORM=offscreen colmap help 2>&1 | head -n 2
else
  echo "install-colmap: could not install colmap; the COLMAP test will be skipped" >&2
fi
exit 0
