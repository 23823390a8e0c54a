#!/usr/bin/env bash
# Renders a poe-calib HTML report in headless Chromium (Debian's `chromium`) and writes a PNG
# screenshot, so that a person (or a test) can see that the page renders with no network.
#
#   scripts/render-report.sh report.html report.png [WIDTHxHEIGHT]
#
# Installs Debian's chromium with apt-get when it is missing and we are root.
set -euo pipefail
html=${1:?usage: render-report.sh REPORT.html OUT.png [WIDTHxHEIGHT]}
png=${2:?usage: render-report.sh REPORT.html OUT.png [WIDTHxHEIGHT]}
size=${3:-1000x4200}
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get install -y chromium >/dev/null 2>&1 || { apt-get update >/dev/null && apt-get install -y chromium >/dev/null; }
  else
    echo "render-report.sh: chromium is not installed (apt-get install chromium)" >&2
    exit 2
  fi
fi
profile=$(mktemp -d)
trap 'rm -rf "$profile"' EXIT
# The flags keep Chromium off the (closed) network and out of the user's profile.
chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
  --disable-background-networking --disable-component-update --disable-sync \
  --user-data-dir="$profile" --hide-scrollbars --window-size="${size/x/,}" \
  --screenshot="$(realpath -m "$png")" "file://$(realpath "$html")" >/dev/null 2>&1
test -s "$png"
echo "rendered $html to $png ($size)"
