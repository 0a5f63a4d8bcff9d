#!/usr/bin/env bash
# Registration throughput over HTTP: starts the release server on SQLite in a
# temporary directory, drives it with the load generator
# (examples/register_load.rs), prints the figures and stops the server.
#   bash benches/registration_load.sh [COUNT] [CONCURRENCY]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
count=${1:-2000}
concurrency=${2:-8}
cargo build --release --bin changedet --example register_load
work=$(mktemp -d)
pid=
trap '[[ -n $pid ]] && kill $pid 2>/dev/null; wait 2>/dev/null; rm -rf "$work"' EXIT
CHANGEDET__SERVER__HTTP_ADDR=127.0.0.1:0 CHANGEDET__SERVER__GRPC_ADDR=127.0.0.1:0 \
CHANGEDET__STORAGE__DATABASE_URL="sqlite://$work/db.sqlite" CHANGEDET__STORAGE__BLOB_DIR="$work/blobs" \
CHANGEDET__LOG__FILTER=warn,changedet=info "$root/target/release/changedet" serve >"$work/log" 2>&1 &
pid=$!
for _ in $(seq 1 100); do grep -q 'changedet listening' "$work/log" && break; sleep 0.1; done
http=$(grep -o 'changedet listening http=[^ ]*' "$work/log" | head -1); http=${http#*http=}
"$root/target/release/examples/register_load" --url "http://$http" --count "$count" --concurrency "$concurrency"
