#!/usr/bin/env bash
# Drives the running binary with the real curl and the real grpcurl: list the
# services by reflection, create a site, register references over both
# protocols, ask for a pairing and a detection over both, and check that the answers agree.
# Run by `make test` after `cargo test` (which builds target/debug/changedet).
set -euo pipefail

root=$(cd "$(dirname "$0")/../.." && pwd)
bin=${CHANGEDET_BIN:-$root/target/debug/changedet}
grpcurl=${GRPCURL:-$root/.deps/bin/grpcurl}
work=$(mktemp -d)
pid=
cleanup() {
  [[ -n $pid ]] && kill "$pid" 2>/dev/null && wait "$pid" 2>/dev/null
  rm -rf "$work"
}
trap cleanup EXIT
passed=0 failed=0
check() { # description, then a command that must succeed
  local what=$1; shift
  if "$@"; then passed=$((passed + 1)); echo "ok - $what"; else failed=$((failed + 1)); echo "not ok - $what"; fi
}
json() { python3 -c "import json,sys; d=json.load(sys.stdin); print(eval(sys.argv[1], {'d': d}))" "$1"; }

CHANGEDET__SERVER__HTTP_ADDR=127.0.0.1:0 CHANGEDET__SERVER__GRPC_ADDR=127.0.0.1:0 \
CHANGEDET__STORAGE__DATABASE_URL="sqlite://$work/db.sqlite" CHANGEDET__STORAGE__BLOB_DIR="$work/blobs" \
CHANGEDET__LOG__FORMAT=text "$bin" serve >"$work/log" 2>&1 &
pid=$!
for _ in $(seq 1 100); do
  grep -q 'changedet listening' "$work/log" && break
  kill -0 "$pid" 2>/dev/null || { cat "$work/log"; echo "server exited"; exit 1; }
  sleep 0.1
done
line=$(grep -o 'changedet listening http=[^ ]* grpc=[^ "]*' "$work/log" | head -1)
http=${line#*http=}; http=${http%% *}
grpc=${line##*grpc=}
echo "# server on http=$http grpc=$grpc"

services=$("$grpcurl" -plaintext "$grpc" list)
check "reflection lists changedet.v1.ReferenceMap" grep -qx 'changedet.v1.ReferenceMap' <<<"$services"
check "reflection lists grpc.health.v1.Health" grep -qx 'grpc.health.v1.Health' <<<"$services"
health=$("$grpcurl" -plaintext "$grpc" grpc.health.v1.Health/Check)
check "gRPC health is SERVING" grep -q SERVING <<<"$health"
check "readyz answers 200" curl -sf "http://$http/readyz" -o /dev/null

created=$(curl -s -w '\n%{http_code}' -X POST "http://$http/v1/sites" -H 'content-type: application/json' -d '{"id":"smoke","name":"Smoke test"}')
check "curl creates a site (201)" test "$(tail -1 <<<"$created")" = 201

camera='{"width":640,"height":480,"fx":512.0,"fy":512.0,"cx":319.5,"cy":239.5,"height_m":0.9,"pitch_rad":0.26}'
with_camera=$(curl -s -w '\n%{http_code}' -X POST "http://$http/v1/sites" -H 'content-type: application/json' -d "{\"id\":\"robots\",\"camera\":$camera}")
check "curl creates a site with a camera (201)" test "$(tail -1 <<<"$with_camera")" = 201
gsite=$("$grpcurl" -plaintext -d '{"site_id":"robots"}' "$grpc" changedet.v1.ReferenceMap/GetSite)
check "grpcurl reads the site's camera back" test "$(json '[d["camera"]["fx"], d["camera"]["heightM"]]' <<<"$gsite")" = "[512, 0.9]"
gbad=$("$grpcurl" -plaintext -d '{"id":"bad","camera":{"width":640,"height":480,"fy":512}}' "$grpc" changedet.v1.ReferenceMap/CreateSite 2>&1 || true)
check "grpcurl camera without fx is InvalidArgument: camera.fx is required" grep -q 'InvalidArgument.*camera.fx: is required' <<<"$(tr '\n' ' ' <<<"$gbad")"

# Each frame is a distinct, valid 4x1 PNG whose colour depends on its number.
frame() { python3 - "$1" <<'PY'
import struct, sys, zlib
r = int(sys.argv[1]) % 256
def chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
raw = b"\x00" + bytes([r, 128, 255 - r]) * 4
png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 1, 8, 2, 0, 0, 0)) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
sys.stdout.buffer.write(png)
PY
}
for i in 0 1 2 3 4; do
  frame "$i" >"$work/f$i.png"
  x=$(python3 -c "print($i * 0.25)")
  code=$(curl -s -o "$work/reg$i.json" -w '%{http_code}' "http://$http/v1/sites/smoke/references" \
    -F "metadata={\"run_id\":\"run-1\",\"index\":$i,\"pose\":{\"x\":$x,\"y\":0.0,\"yaw\":0.0},\"captured_at\":\"2026-12-01T10:00:0${i}Z\"};type=application/json" \
    -F "image=@$work/f$i.png;type=image/png")
  check "curl registers frame $i (201)" test "$code" = 201
done
b64=$(frame 9 | base64 -w0)
reg=$("$grpcurl" -plaintext -d "{\"site_id\":\"smoke\",\"run_id\":\"run-1\",\"index\":5,\"pose\":{\"x\":1.25,\"y\":0,\"yaw\":0},\"captured_at\":\"2026-12-01T10:00:05Z\",\"image\":\"$b64\"}" \
  "$grpc" changedet.v1.ReferenceMap/RegisterReference)
check "grpcurl registers frame 5" grep -q '"index": "5"' <<<"$reg"
dup=$("$grpcurl" -plaintext -d "{\"site_id\":\"smoke\",\"run_id\":\"run-1\",\"index\":5,\"pose\":{\"x\":1.25,\"y\":0,\"yaw\":0},\"captured_at\":\"2026-12-01T10:00:05Z\",\"image\":\"$b64\"}" \
  "$grpc" changedet.v1.ReferenceMap/RegisterReference 2>&1 || true)
check "grpcurl duplicate is AlreadyExists" grep -q 'AlreadyExists' <<<"$dup"

via_http=$(curl -s -X POST "http://$http/v1/sites/smoke/pair" -H 'content-type: application/json' \
  -d '{"pose":{"x":0.76,"y":0.02,"yaw":0.004},"options":{"sequence_half_length":2}}')
via_grpc=$("$grpcurl" -plaintext -d '{"site_id":"smoke","pose":{"x":0.76,"y":0.02,"yaw":0.004},"options":{"sequence_half_length":2}}' \
  "$grpc" changedet.v1.ReferenceMap/Pair)
http_match=$(json 'd["matched"]["reference"]["index"]' <<<"$via_http")
grpc_match=$(json 'd["matched"]["reference"]["index"]' <<<"$via_grpc")
check "curl pairing matches frame 3" test "$http_match" = 3
check "grpcurl pairing matches the same frame" test "$grpc_match" = '3'
check "sequences agree (T=2: frames 1..5)" test "$(json '[r["reference"]["index"] for r in d["sequence"]]' <<<"$via_http")" = "[1, 2, 3, 4, 5]"
check "gRPC sequence has 5 frames" test "$(json 'len(d["sequence"])' <<<"$via_grpc")" = 5
far=$(curl -s -w '\n%{http_code}' -X POST "http://$http/v1/sites/smoke/pair" -H 'content-type: application/json' -d '{"pose":{"x":50,"y":0,"yaw":0}}')
check "curl far pose is 422" test "$(tail -1 <<<"$far")" = 422
farg=$("$grpcurl" -plaintext -d '{"site_id":"smoke","pose":{"x":50,"y":0,"yaw":0}}' "$grpc" changedet.v1.ReferenceMap/Pair 2>&1 || true)
check "grpcurl far pose is FailedPrecondition" grep -q 'FailedPrecondition' <<<"$farg"

# Detection on the same frames: curl and grpcurl, then the stored change and its overlay.
check "reflection lists changedet.v1.ChangeDetection" grep -qx 'changedet.v1.ChangeDetection' <<<"$services"
live=$(curl -s -w '\n%{http_code}' "http://$http/v1/sites/smoke/detect" \
  -F 'metadata={"pose":{"x":0.76,"y":0.02,"yaw":0.004},"captured_at":"2026-12-01T11:00:00Z","options":{"pairing":{"sequence_half_length":2}}};type=application/json' \
  -F "image=@$work/f3.png;type=image/png")
check "curl detection is 201" test "$(tail -1 <<<"$live")" = 201
change_id=$(head -n -1 <<<"$live" | json 'd["id"]')
check "curl detection pairs frame 3" test "$(head -n -1 <<<"$live" | json 'd["reference"]["index"]')" = 3
check "curl overlay is a PNG" test "$(curl -s -o /dev/null -w '%{http_code} %{content_type}' "http://$http/v1/sites/smoke/changes/$change_id/overlay.png")" = "200 image/png"
gchange=$("$grpcurl" -plaintext -d "{\"site_id\":\"smoke\",\"change_id\":\"$change_id\"}" "$grpc" changedet.v1.ChangeDetection/GetChange)
check "grpcurl reads the stored change" grep -q "\"id\": \"$change_id\"" <<<"$gchange"
gdetect=$("$grpcurl" -plaintext -d "{\"site_id\":\"smoke\",\"pose\":{\"x\":0.76,\"y\":0.02,\"yaw\":0.004},\"captured_at\":\"2026-12-01T11:00:01Z\",\"image\":\"$(base64 -w0 "$work/f3.png")\"}" \
  "$grpc" changedet.v1.ChangeDetection/Detect)
check "grpcurl detection answers with a mask" grep -q '"maskPng"' <<<"$gdetect"
gfar=$("$grpcurl" -plaintext -d "{\"site_id\":\"smoke\",\"pose\":{\"x\":50,\"y\":0,\"yaw\":0},\"captured_at\":\"2026-12-01T11:00:01Z\",\"image\":\"$(base64 -w0 "$work/f3.png")\"}" \
  "$grpc" changedet.v1.ChangeDetection/Detect 2>&1 || true)
check "grpcurl detection far from every reference is FailedPrecondition" grep -q 'FailedPrecondition' <<<"$gfar"
listed=$(curl -s "http://$http/v1/sites/smoke/changes")
check "curl lists both changes, the later capture first" test "$(json '[len(d["changes"]), d["changes"][1]["id"]]' <<<"$listed")" = "[2, '$change_id']"
glisted=$("$grpcurl" -plaintext -d '{"site_id":"smoke","limit":1,"until":"2026-12-01T11:00:01Z"}' "$grpc" changedet.v1.ChangeDetection/ListChanges)
check "grpcurl lists the change captured before 11:00:01" grep -q "\"id\": \"$change_id\"" <<<"$glisted"
# Watching, resumed after the first change: the second (grpcurl's) is replayed, then the stream stays open.
second_id=$(json 'd["change"]["id"]' <<<"$gdetect")
watched=$(curl -s -N --max-time 3 -H "Last-Event-ID: $change_id" "http://$http/v1/sites/smoke/changes/watch" || true)
check "curl watch resumed by Last-Event-ID replays the later change" grep -qx "id: $second_id" <<<"$watched"
check "curl watch does not repeat the change it resumed after" test "$(grep -c "^id: $change_id" <<<"$watched")" = 0
gwatched=$("$grpcurl" -plaintext -max-time 3 -d "{\"site_id\":\"smoke\",\"after\":\"$change_id\"}" "$grpc" \
  changedet.v1.ChangeDetection/WatchChanges 2>&1 || true)
check "grpcurl watch after the first change streams the later one" grep -q "\"id\": \"$second_id\"" <<<"$gwatched"

# Without ONNX Runtime the server refuses to start and says how to get it.
missing=$(env -u ORT_DYLIB_PATH CHANGEDET__INFERENCE__ORT_DYLIB_PATH="$work/nowhere.so" CHANGEDET__SERVER__HTTP_ADDR=127.0.0.1:0 \
  CHANGEDET__SERVER__GRPC_ADDR=127.0.0.1:0 CHANGEDET__STORAGE__DATABASE_URL="sqlite://$work/db2.sqlite" \
  CHANGEDET__STORAGE__BLOB_DIR="$work/blobs2" "$bin" serve 2>&1 && echo "started anyway" || true)
check "a missing ONNX Runtime fails the start with instructions" grep -q 'make deps' <<<"$missing"
bad=$(CHANGEDET__PAIRING__MAX_YAW_DEG=lots "$bin" serve 2>&1 || true)
check "a bad config value names its key" grep -q 'pairing.max_yaw_deg' <<<"$bad"

echo "api_smoke: $passed passed, $failed failed"
[[ $failed -eq 0 ]]
