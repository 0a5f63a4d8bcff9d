#!/usr/bin/env bash
# Registration throughput over HTTP: starts the release server on SQLite in a temporary directory,
# drives it with the load generator (examples/register_load.rs), prints the figures and stops the server.
#   bash benches/registration_load.sh [COUNT] [CONCURRENCY]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
count=${1:-2000}
concurrency=${2:-8}
cargo build --release --bin changedet --example register_load
work=$(mktemp -d)
# shellcheck source=../scripts/lib/release_server.sh
source "$root/scripts/lib/release_server.sh"
start_release_server "$work"
"$root/target/release/examples/register_load" --url "http://$HTTP_ADDR" --count "$count" --concurrency "$concurrency"
stop_release_server
rm -rf "$work"
