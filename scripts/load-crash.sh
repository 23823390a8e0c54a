#!/usr/bin/env bash
# A scripted load test: start a daemon, run a mixed load (8 robot processes streaming batches
# and calibrating), kill -9 the daemon midway, restart it, and check that nothing acknowledged
# was lost: the load generator's own `lost` count (sent but never acknowledged, or acknowledged
# but missing from the daemon's count) must be 0, and the daemon's total must equal what was
# acknowledged. Exits non-zero otherwise.
#
#   scripts/load-crash.sh [ROBOTS] [SECONDS]        (default 8 robots, 8 s)
#
# Uses target/release/poe-calib (built if missing) or $POE_CALIB.
set -euo pipefail
cd "$(dirname "$0")/.."
ROBOTS=${1:-8}
SECONDS_=${2:-8}
BIN=${POE_CALIB:-target/release/poe-calib}
[ -x "$BIN" ] || cargo build --release --quiet
NS="crash-$$"
DIR=$(mktemp -d /tmp/poe-calib-crash.XXXXXX)
DAEMON=""
cleanup() {
  [ -n "$DAEMON" ] && kill -TERM "$DAEMON" 2>/dev/null && wait "$DAEMON" 2>/dev/null || true
  rm -rf "$DIR" "/tmp/poe-calib-${USER:-user}/$NS" "${XDG_RUNTIME_DIR:-/nonexistent}/poe-calib/$NS"
  rm -f /dev/shm/poe_"$NS".* 2>/dev/null || true
}
trap cleanup EXIT

start_daemon() {
  "$BIN" serve --namespace "$NS" --data-dir "$DIR/data" 2>>"$DIR/daemon.log" &
  DAEMON=$!
}

start_daemon
"$BIN" status --namespace "$NS" >/dev/null          # waits until the daemon answers
echo "load-crash: $ROBOTS robots for $SECONDS_ s in namespace $NS"
"$BIN" load --namespace "$NS" --robots "$ROBOTS" --duration "$SECONDS_" --batch 200 \
  --calibrate-every 25 --keep --json >"$DIR/load.json" &
LOAD=$!
sleep "$(awk "BEGIN { print $SECONDS_ / 2 }")"
echo "load-crash: kill -9 the daemon (pid $DAEMON)"
kill -KILL "$DAEMON"
wait "$DAEMON" 2>/dev/null || true
sleep 0.5
start_daemon
echo "load-crash: daemon restarted (pid $DAEMON)"
if ! wait "$LOAD"; then
  echo "load-crash: FAIL: the load generator failed" >&2
  cat "$DIR/load.json" >&2 || true
  exit 1
fi
cat "$DIR/load.json"
field() { sed -n "s/^  \"$1\": \([0-9.]*\),*$/\1/p" "$DIR/load.json"; }
LOST=$(field lost)
ACKED=$(field samples_acked)
STORED=$("$BIN" status --namespace "$NS" --json | sed -n 's/^ *"samples": \([0-9]*\),*$/\1/p' | awk '{ s += $1 } END { print s }')
echo "load-crash: acknowledged $ACKED, stored $STORED, lost $LOST"
if [ "$LOST" != "0" ] || [ "$ACKED" != "$STORED" ]; then
  echo "load-crash: FAIL" >&2
  exit 1
fi
echo "load-crash: PASS"
