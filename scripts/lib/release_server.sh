# Sourced by the benchmark and evaluation scripts: one way to run the release server on a scratch
# SQLite database and blob folder (or on the database that CHANGEDET_BENCH_DATABASE_URL names).
#   start_release_server WORK   starts `changedet serve` with its data in WORK on free ports, waits until
#                               /readyz answers 200 and sets SERVER_PID, HTTP_ADDR and GRPC_ADDR
#   stop_release_server         stops it (also done on exit)
# Other CHANGEDET__* variables in the environment (a detector model, a timeout) reach the server.
project_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
CHANGEDET_BIN=${CHANGEDET_BIN:-$project_root/target/release/changedet}
# The ONNX Runtime `make deps` installed, unless the caller (the Makefile, a user) named one.
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  ORT_DYLIB_PATH=$(ls "$project_root"/.deps/onnxruntime-*/libonnxruntime.so.* 2>/dev/null | head -1 || true)
  export ORT_DYLIB_PATH
fi

start_release_server() {
  local work=$1
  mkdir -p "$work"
  CHANGEDET__SERVER__HTTP_ADDR=127.0.0.1:0 CHANGEDET__SERVER__GRPC_ADDR=127.0.0.1:0 \
    CHANGEDET__STORAGE__DATABASE_URL="${CHANGEDET_BENCH_DATABASE_URL:-sqlite://$work/db.sqlite}" \
    CHANGEDET__STORAGE__BLOB_DIR="$work/blobs" \
    CHANGEDET__LOG__FILTER="${CHANGEDET__LOG__FILTER:-warn,changedet=info}" \
    "$CHANGEDET_BIN" serve >"$work/server.log" 2>&1 &
  SERVER_PID=$!
  trap stop_release_server EXIT
  local line=
  for _ in $(seq 1 600); do
    line=$(grep -o 'changedet listening http=[^ ]* grpc=[^ "]*' "$work/server.log" | head -1 || true)
    [ -n "$line" ] && break
    kill -0 "$SERVER_PID" 2>/dev/null || { cat "$work/server.log" >&2; return 1; }
    sleep 0.1
  done
  [ -n "$line" ] || { echo "the server did not start; log: $work/server.log" >&2; return 1; }
  HTTP_ADDR=${line#*http=}; HTTP_ADDR=${HTTP_ADDR%% *}
  GRPC_ADDR=${line#*grpc=}
  for _ in $(seq 1 100); do
    curl -sf "http://$HTTP_ADDR/readyz" -o /dev/null && return 0
    sleep 0.1
  done
  echo "the server at $HTTP_ADDR never became ready: $(curl -s "http://$HTTP_ADDR/readyz")" >&2
  return 1
}

stop_release_server() {
  if [ -n "${SERVER_PID:-}" ]; then
    kill "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
    SERVER_PID=
  fi
}
