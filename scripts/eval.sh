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
# EVAL_WORK keeps the server's database and blobs between calls, so the references are registered once
# for several models (the descriptor model must stay the same).
work=${EVAL_WORK:-$(mktemp -d)}
export CHANGEDET__SERVER__REQUEST_TIMEOUT_S=120
[ -n "${DETECTOR:-}" ] && export CHANGEDET__INFERENCE__DETECTOR_MODEL="$DETECTOR"
# shellcheck source=lib/release_server.sh
source "$root/scripts/lib/release_server.sh"
CHANGEDET__LOG__FILTER=warn,changedet=info start_release_server "$work"
configs=${EVAL_CONFIGS:-":"}
IFS='|' read -ra entries <<<"$configs"
for entry in "${entries[@]}"; do
  label=${entry%%:*}
  # shellcheck disable=SC2086
  "$CHANGEDET_BIN" eval --grpc "http://$GRPC_ADDR" "$@" ${label:+--label "$label"} ${entry#*:}
done
stop_release_server
[ -n "${EVAL_WORK:-}" ] || rm -rf "$work"
