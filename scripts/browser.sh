#!/usr/bin/env bash
# Install the browser the review-page tests drive: Debian's chromium (headless, software GL).
# Playwright for Python (a dev dependency) drives it by path; it never downloads a browser.
set -euo pipefail

CHROMIUM="${CONCORD_CHROMIUM:-/usr/bin/chromium}"
if [ ! -x "$CHROMIUM" ]; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null; then SUDO="sudo"; fi
  $SUDO apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium
fi
"$CHROMIUM" --version >/dev/null 2>&1 || { echo "$CHROMIUM does not start" >&2; exit 1; }
