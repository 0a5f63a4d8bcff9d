#!/usr/bin/env bash
# The detector on identical frames: sends registered reference frames back as live frames at their own
# (SLAM) pose, so each pairs with itself at 0 m and stage 1 sees two equal images, and prints the changed
# pixels the service reports for each (`changed_pixels`). Anything above 0 is a false change
# that no alignment error explains (docs/results.md). Needs the references on the server already: run it
# on the EVAL_WORK folder of a `scripts/eval.sh` call, which registered the sites `eval-<domain>`.
#
#   EVAL_WORK=data/training/eval-work [DETECTOR=models/X.onnx] scripts/identical_pairs.sh DATA [INDEX ...]
#
# DATA is the data set that eval registered; INDEX are frame numbers of each domain's first reference run
# (default 10 20 30).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
data=${1:?usage: EVAL_WORK=DIR scripts/identical_pairs.sh DATA [INDEX ...]}
shift
indices=("$@")
[ ${#indices[@]} -gt 0 ] || indices=(10 20 30)
work=${EVAL_WORK:?EVAL_WORK must be the folder of a scripts/eval.sh server that registered DATA}
[ -n "${DETECTOR:-}" ] && export CHANGEDET__INFERENCE__DETECTOR_MODEL="$DETECTOR"
# shellcheck source=lib/release_server.sh
source "$root/scripts/lib/release_server.sh"
start_release_server "$work"
manifest="$data/manifest.json"
for domain in $(jq -r '.domains[].domain' "$manifest"); do
  counts=()
  for index in "${indices[@]}"; do
    frame=$(jq -c --arg d "$domain" --argjson i "$index" \
      '[.domains[] | select(.domain == $d) | .runs[] | select(.kind == "reference")][0].frames[$i]' "$manifest")
    pose=$(jq -c '.slam_pose' <<<"$frame")
    [ "$pose" != null ] || { echo "$domain: no reference frame $index" >&2; exit 1; }
    metadata=$(jq -cn --argjson pose "$pose" '{pose: $pose, captured_at: "2026-01-01T00:00:00Z"}')
    answer=$(curl -sS --fail-with-body -F "metadata=$metadata" -F "image=@$data/$(jq -r '.rgb' <<<"$frame")" \
      "http://$HTTP_ADDR/v1/sites/eval-$domain/detect")
    counts+=("$(jq '.changed_pixels' <<<"$answer")")
  done
  echo "$domain: changed pixels on identical pairs (reference frames ${indices[*]}): ${counts[*]}"
done
stop_release_server
