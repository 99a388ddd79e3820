#!/usr/bin/env bash
# The main job (`make run-trace`): one run of the containerised testbed.
#
#   scripts/run-trace.sh TRACE SEQUENCE POLICY MODE
#     TRACE     foot1..foot8 (Ghent 4G) or a trace file     SEQUENCE  euroc-micro, V101..V103,
#     POLICY    adaptslam random drop_oldest orbbuf          room1, room6 (rendered if absent)
#               bruteforce orbslam3                           MODE      stereo | stereo-inertial
#
# Environment: LINK_SCALE (share of the trace for SLAM, default 0.01), TIME_SCALE (default 0.1: this Python device tracks at 3-10 fps and local BA stalls tracking),
# DELAY_MS (one-way, default 20), SEED (trial seed: run.seed and selection.seed, default 0),
# DEVICE_SETS (extra device config overrides, one KEY=VALUE per line), RUN_ID (default <time>-<trace>-<sequence>-<policy>-<mode>),
# RUN_TIMEOUT_S (default 3600), ADAPTSLAM_BIN (venv bin folder), ADAPTSLAM_SHARED / ADAPTSLAM_CACHE / ADAPTSLAM_RESULTS
# (host folders), PROBE=1 (data-path probe instead of SLAM), NO_DOCKER=1 (in-process path).
# Steps: check the names, build missing images (make images), render the sequence if it is not
# cached, run the stack (scripts/stack.py), print results/<run-id>/ and the headline table.
# Without a Docker engine it stops with one clear message (exit 3); NO_DOCKER=1 runs the
# in-process path (`adaptslam run --edge inproc`) instead. Exit: 0 ok, 1 run failed (partial
# results kept, marked INCOMPLETE), 2 bad input, 3 no Docker engine.
set -uo pipefail
cd "$(dirname "$0")/.."
project=$(pwd)
say() { echo "run-trace: $*"; }
die() { echo "run-trace: error: $1" >&2; exit "${2:-1}"; }

[ $# -eq 4 ] || die "usage: scripts/run-trace.sh TRACE SEQUENCE POLICY MODE" 2
TRACE=$1 SEQUENCE=$2 POLICY=$3 MODE=$4
BIN=${ADAPTSLAM_BIN:-$project/.venv/bin}   # a snapshot run (adaptslam sweep --snapshot) passes its venv
[ -x "$BIN/adaptslam" ] || die "$BIN/adaptslam missing: run \`make setup\`"
export ADAPTSLAM_SHARED=${ADAPTSLAM_SHARED:-$(cd "$project/.." && pwd)/shared}
export ADAPTSLAM_CACHE=${ADAPTSLAM_CACHE:-$project/data}
export ADAPTSLAM_RESULTS=${ADAPTSLAM_RESULTS:-$project/results}
LINK_SCALE=${LINK_SCALE:-0.01} TIME_SCALE=${TIME_SCALE:-0.1} DELAY_MS=${DELAY_MS:-20}
SEED=${SEED:-0}
case "$SEED" in ''|*[!0-9]*) die "SEED must be a non-negative integer (got '$SEED')" 2 ;; esac
# DEVICE_SETS: extra device config overrides, one KEY=VALUE per line (a sweep's ablation)
dev_sets=() stack_sets=()
while IFS= read -r kv; do
  [ -z "${kv// }" ] && continue
  case "$kv" in ?*=*) ;; *) die "DEVICE_SETS: expected KEY=VALUE lines, got '$kv'" 2 ;; esac
  dev_sets+=(--set "$kv") stack_sets+=(--device-set "$kv")
done <<<"${DEVICE_SETS:-}"

# ---- 1. names (one clear line each, exit 2)
err=$("$BIN/adaptslam" traces info "$TRACE" 2>&1 >/dev/null) ||
  die "${err##*error: }" 2
case " adaptslam random drop_oldest orbbuf bruteforce orbslam3 " in
  *" $POLICY "*) ;;
  *) die "unknown policy '$POLICY' (adaptslam, random, drop_oldest, orbbuf, bruteforce, orbslam3)" 2 ;;
esac
case "$MODE" in stereo|stereo-inertial) ;; *) die "unknown mode '$MODE' (stereo, stereo-inertial)" 2 ;; esac
need_render=0
if ! err=$("$BIN/adaptslam" sequences info "$SEQUENCE" 2>&1 >/dev/null); then
  if "$BIN/adaptslam" sequences list 2>/dev/null | awk 'NR>1 {print $1}' | grep -qx "$SEQUENCE"; then
    need_render=1
  else
    die "unknown sequence: ${err##*error: }" 2
  fi
fi
RUN_ID=${RUN_ID:-$(date -u +%Y%m%d-%H%M%S)-$TRACE-$SEQUENCE-$POLICY-$MODE}
run_dir=$ADAPTSLAM_RESULTS/$RUN_ID
say "run $RUN_ID: trace $TRACE (link scale $LINK_SCALE, time scale $TIME_SCALE), sequence" \
    "$SEQUENCE, policy $POLICY, mode $MODE"

# ---- 2. the sequence (renders are cached by `adaptslam sequences render`)
if [ $need_render = 1 ]; then
  say "rendering $SEQUENCE (not cached yet; progress below)"
  "$BIN/adaptslam" sequences render "$SEQUENCE" || die "rendering $SEQUENCE failed"
fi

# ---- 3. Docker present? else the in-process path, saying why
why=""
if [ "${NO_DOCKER:-0}" = 1 ]; then why="NO_DOCKER=1"
elif ! command -v docker >/dev/null 2>&1; then why="docker is not installed"
elif ! docker info >/dev/null 2>&1; then why="the Docker engine is not reachable"
elif ! docker compose version >/dev/null 2>&1 && ! command -v docker-compose >/dev/null 2>&1; then
  why="neither \`docker compose\` nor \`docker-compose\` is installed"
fi
if [ -n "$why" ] && [ "${NO_DOCKER:-0}" != 1 ]; then
  die "containers unavailable ($why); nothing was run. Start the Docker engine, or run the in-process path (same trace applied to message delivery, no containers) with NO_DOCKER=1" 3
fi
if [ -n "$why" ]; then
  say "running the in-process path ($why)" \
      "(adaptslam run --edge inproc, same trace applied to message delivery)"
  mkdir -p "$run_dir"
  "$BIN/adaptslam" run --sequence "$SEQUENCE" --policy "$POLICY" --mode "$MODE" --edge inproc \
    --out "$run_dir/device" --set "upload.policy=$POLICY" --set "run.seed=$SEED" \
    --set "selection.seed=$SEED" --set "link.share=$LINK_SCALE" \
    --set "link.up_trace=$TRACE" --set "link.down_trace=$TRACE" --set "link.time_scale=$TIME_SCALE" \
    "${dev_sets[@]}" ||
    { echo "in-process run failed" >"$run_dir/INCOMPLETE"; die "the in-process run failed"; }
  "$BIN/adaptslam" report --run-dir "$run_dir/device" --out "$run_dir" --run-id "$RUN_ID" ||
    { echo "report failed" >"$run_dir/INCOMPLETE"; die "the report failed"; }
  echo "in-process path ($why)" >"$run_dir/PATH"
  say "results in $run_dir/ (in-process path, not containers: $why):"
  ls -1 "$run_dir" | sed 's/^/    /'
  "$BIN/python" -c 'import sys; from pathlib import Path; sys.path.insert(0, "scripts")
import stack; print(stack.headline(Path(sys.argv[1])))' "$run_dir"
  exit 0
fi

# ---- 4. images (content-hash tags: only changed inputs rebuild)
say "checking container images (first build: a few minutes)"
tags=$(scripts/build-images.sh) || die "building the images failed (see build/images/*.log)"
eval "$tags"
export ADAPTSLAM_APP_IMAGE ADAPTSLAM_NETEM_IMAGE ADAPTSLAM_EVAL_IMAGE

# ---- 5. the stack
probe=()
[ "${PROBE:-0}" = 1 ] && probe=(--probe)
exec "$BIN/python" scripts/stack.py --run-id "$RUN_ID" --trace "$TRACE" --sequence "$SEQUENCE" \
  --policy "$POLICY" --mode "$MODE" --seed "$SEED" --link-scale "$LINK_SCALE" --time-scale "$TIME_SCALE" \
  --delay-ms "$DELAY_MS" --timeout "${RUN_TIMEOUT_S:-3600}" --shared "$ADAPTSLAM_SHARED" \
  --cache "$ADAPTSLAM_CACHE" --results "$ADAPTSLAM_RESULTS" "${stack_sets[@]}" "${probe[@]}"
