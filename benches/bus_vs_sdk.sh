#!/usr/bin/env bash
# `sorter bus bench` beside the official Python SDK's own sync-write + sync-read loop, both against one
# `sorter bus sim`. The SDK comes from the venv (target/sdk-venv) that the SDK interop test in tests/bus_cli.rs
# makes; when it is missing, that test is run first to make it.
# Usage: benches/bus_vs_sdk.sh [CYCLES]
set -euo pipefail
cd "$(dirname "$0")/.."
cycles=${1:-5000}
cargo build --release -q
python=target/sdk-venv/bin/python
if [ ! -x "$python" ]; then
  echo "no $python yet: making it with the SDK interop test" >&2
  cargo test -q --test bus_cli the_official_python_sdk_drives_the_simulated_arm >&2
fi
link=$(mktemp -u /tmp/sorter-bench-XXXXXX)
target/release/sorter bus sim --link "$link" >/dev/null 2>&1 &
sim=$!
trap 'kill -INT $sim 2>/dev/null; wait $sim 2>/dev/null || true' EXIT
for _ in $(seq 100); do [ -e "$link" ] && break; sleep 0.05; done
echo "sorter: $(target/release/sorter bus bench --port "$link" --cycles "$cycles" --json | tr -d ' \n')"
echo "sdk:    $("$python" benches/sdk_cycle.py "$link" "$cycles")"
