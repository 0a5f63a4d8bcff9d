#!/usr/bin/env bash
# Runs `changedet eval` against a fresh release server that serves DETECTOR (default: the shipped model):
# starts it on a temporary SQLite database and blob folder, waits until /readyz answers 200, runs the
# evaluation with the remaining arguments, stops the server. Registration happens once per server, so
# several configurations of one model are evaluated in one call with EVAL_CONFIGS (see below).
#
#   scripts/eval.sh --data data/training/sim-test --domains store,office,hallway --label proposed
#   DETECTOR=models/baseline.onnx scripts/eval.sh --data ... --label baseline
#   EVAL_CONFIGS="proposed:|no-warp:--no-warp|T1:--sequence-half-length 1" scripts/eval.sh --data ...
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bin=${CHANGEDET_BIN:-$root/target/release/changedet}
# EVAL_WORK keeps the server's database and blobs between calls, so the references are registered once
# for several models (the descriptor model must stay the same).
work=${EVAL_WORK:-$(mktemp -d)}
keep=${EVAL_WORK:+yes}
mkdir -p "$work"
http_port=${EVAL_HTTP_PORT:-18080}
grpc_port=${EVAL_GRPC_PORT:-15051}
export CHANGEDET__STORAGE__DATABASE_URL="sqlite://$work/db.sqlite"
export CHANGEDET__STORAGE__BLOB_DIR="$work/blobs"
export CHANGEDET__SERVER__HTTP_ADDR="127.0.0.1:$http_port"
export CHANGEDET__SERVER__GRPC_ADDR="127.0.0.1:$grpc_port"
export CHANGEDET__SERVER__REQUEST_TIMEOUT_S=120
export CHANGEDET__LOG__FILTER=warn
[ -n "${DETECTOR:-}" ] && export CHANGEDET__INFERENCE__DETECTOR_MODEL="$DETECTOR"
"$bin" serve >"$work/server.log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null; wait $pid 2>/dev/null; [ -n "$keep" ] || rm -rf "$work"' EXIT
for _ in $(seq 1 120); do
  curl -sf "http://127.0.0.1:$http_port/readyz" -o /dev/null && break
  kill -0 $pid 2>/dev/null || { cat "$work/server.log"; exit 1; }
  sleep 0.5
done
configs=${EVAL_CONFIGS:-}
if [ -z "$configs" ]; then
  "$bin" eval --grpc "http://127.0.0.1:$grpc_port" "$@"
else
  IFS='|' read -ra entries <<<"$configs"
  for entry in "${entries[@]}"; do
    label=${entry%%:*}
    # shellcheck disable=SC2086
    "$bin" eval --grpc "http://127.0.0.1:$grpc_port" "$@" --label "$label" ${entry#*:}
  done
fi
