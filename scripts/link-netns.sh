#!/usr/bin/env bash
# Robots on another host, by hand: two Linux network namespaces joined by a veth pair play the
# daemon's host (A) and a robot's host (B), each with its own iceoryx2 namespace; `poe-calib link`
# runs on both. A robot on B registers, pushes and calibrates; then the veth goes down for 3 s
# during a push, which must still complete with every sample stored once.
# The same scenario runs as tests/link.rs. Needs root (ip netns) and a release build.
#
#   cargo build --release && sudo scripts/link-netns.sh
set -euo pipefail
B=${POE_CALIB:-$(cd "$(dirname "$0")/.." && pwd)/target/release/poe-calib}
work=$(mktemp -d)
export POE_CALIB_RUNTIME_DIR=$work/runtime
pids=()
cleanup() {
  # Every process inside the two namespaces (the daemon and the links), then the namespaces.
  for n in poe-host-a poe-host-b; do
    ip netns pids "$n" 2>/dev/null | xargs -r kill 2>/dev/null || true
  done
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  sleep 0.5
  ip netns del poe-host-a 2>/dev/null || true
  ip netns del poe-host-b 2>/dev/null || true
  rm -f /dev/shm/poe_lka.* /dev/shm/poe_lkb.*
  rm -rf "$work"
}
trap cleanup EXIT
ip netns add poe-host-a
ip netns add poe-host-b
ip link add poe-va type veth peer name poe-vb
ip link set poe-va netns poe-host-a
ip link set poe-vb netns poe-host-b
ip -n poe-host-a addr add 10.77.0.1/24 dev poe-va
ip -n poe-host-b addr add 10.77.0.2/24 dev poe-vb
for n in poe-host-a poe-host-b; do ip -n $n link set lo up; done
ip -n poe-host-a link set poe-va up
ip -n poe-host-b link set poe-vb up
A() { ip netns exec poe-host-a "$B" "$@"; }
Bh() { ip netns exec poe-host-b "$B" "$@"; }
A serve --namespace lka --data-dir "$work/data" 2>"$work/serve.log" & pids+=($!)
A link --namespace lka --listen tcp/10.77.0.1:7447 2>"$work/link-a.log" & pids+=($!)
Bh link --namespace lkb --connect tcp/10.77.0.1:7447 2>"$work/link-b.log" & pids+=($!)
until Bh status --namespace lkb >/dev/null 2>&1; do sleep 0.2; done
echo "== linked: host B sees the daemon on host A"
"$B" simulate --truth puma560-actual --poses 40 --out "$work/d.json" >/dev/null
cred=$(Bh register --namespace lkb --robot arm --model puma560-nominal --json | sed 's/.*"credential":"\([0-9a-f]*\)".*/\1/')
Bh push --namespace lkb --robot arm --credential "$cred" --data "$work/d.json"
Bh calibrate --namespace lkb --robot arm --credential "$cred" --out "$work/cal.json" | tail -2
"$B" simulate --truth puma560-actual --poses 5000 --seed 9 --out "$work/big.json" >/dev/null
echo "== pushing 5000 samples from B while the veth is down for 2 s"
Bh push --namespace lkb --robot arm --credential "$cred" --data "$work/big.json" & push=$!
sleep 0.2; ip -n poe-host-b link set poe-vb down; sleep 2; ip -n poe-host-b link set poe-vb up
wait $push
A status --namespace lka
