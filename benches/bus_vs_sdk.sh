#!/usr/bin/env bash
# `sorter bus bench` beside the official Python SDK's own sync-write + sync-read loop, both against one
# `sorter bus sim`. Needs the SDK venv that `cargo test --test sdk_interop` makes (target/sdk-venv).
# Usage: benches/bus_vs_sdk.sh [CYCLES]
set -euo pipefail
cd "$(dirname "$0")/.."
cycles=${1:-5000}
cargo build --release -q
python=target/sdk-venv/bin/python
[ -x "$python" ] || { echo "no $python: run 'cargo test --test sdk_interop' once" >&2; exit 1; }
link=$(mktemp -u /tmp/sorter-bench-XXXXXX)
target/release/sorter bus sim --link "$link" >/dev/null 2>&1 &
sim=$!
trap 'kill -INT $sim 2>/dev/null; wait $sim 2>/dev/null || true' EXIT
for _ in $(seq 100); do [ -e "$link" ] && break; sleep 0.05; done
echo "sorter: $(target/release/sorter bus bench --port "$link" --cycles "$cycles" --json | tr -d ' \n')"
echo "sdk:    $("$python" benches/sdk_cycle.py "$link" "$cycles")"
