#!/usr/bin/env bash
# Detection under load over HTTP: renders a small office data set, starts the release server with the
# shipped models on SQLite in a temporary directory, registers the references near the live frames and
# sends REQUESTS detections at each concurrency (examples/detect_load.rs), then stops the server.
# With --camera the site is created with the data set's camera (stage 1 then refines DIS with the
# two-view geometry).
#   bash benches/detection_load.sh [REQUESTS] [CONCURRENCY,...] [--camera]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
requests=${1:-40}
levels=${2:-1,2,4}
cargo build --release --bin changedet --example detect_load
work=$(mktemp -d)
"$root/target/release/changedet" sim --preset small --domains office --seed 5 --live-runs 1 --live-frames 10 \
  --out "$work/data" >/dev/null
# shellcheck source=../scripts/lib/release_server.sh
source "$root/scripts/lib/release_server.sh"
CHANGEDET__SERVER__REQUEST_TIMEOUT_S=120 start_release_server "$work/server"
"$root/target/release/examples/detect_load" --url "http://$HTTP_ADDR" --data "$work/data" \
  --requests "$requests" --concurrency "$levels" "${@:3}"
stop_release_server
rm -rf "$work"
