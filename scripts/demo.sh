#!/usr/bin/env bash
# teto_ros demo (`make demo`): the live path end to end on the bundled sample bag.
#
#   1. set up if needed (scripts/setup.sh) and source install/teto_env.sh;
#   2. start a recorder (teto_ros.nodes.recorder) and tracker_node, then play bags/sample with
#      bag_player: three processes talking over DDS on the loopback (own ROS_DOMAIN_ID);
#   3. stop them cleanly (SIGINT); the recorder leaves out/demo_bag (rosbag2 MCAP with every
#      tracker output and /diagnostics);
#   4. render out/demo.mp4 (events | tracks | flow) and print a summary: messages per topic,
#      output rate, latency p50/p95, and accuracy against the sample's ground truth
#      (flow EPE, TAP delta_avg). The summary is also written to out/summary.txt / .json.
#
# Environment knobs: TETO_DEMO_BAG (default bags/sample), TETO_DEMO_RATE (playback rate,
# default 0.25: slow motion, so that a 2-core CPU estimates and renders most of the 30 Hz
# outputs; 1.0 = real time, the node then coalesces what it cannot keep up with), TETO_DEMO_DOMAIN (ROS_DOMAIN_ID, default 42), TETO_DEMO_OUT (default out).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
if [ -z "${TETO_ROS_ROOT:-}" ] || ! python -c 'import rclpy, event_camera_msgs.msg' >/dev/null 2>&1; then
    bash scripts/setup.sh
    # shellcheck disable=SC1091
    source install/teto_env.sh
fi
# run the nodes from this checkout (python -m), whatever copy install/ holds
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
export ROS_DOMAIN_ID="${TETO_DEMO_DOMAIN:-42}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# large images over shared memory (64 MB segment), as the launch files do; see docs/nodes.md
export FASTDDS_DEFAULT_PROFILES_FILE="${FASTDDS_DEFAULT_PROFILES_FILE:-$ROOT/config/fastdds_shm.xml}"
PY="$ROOT/.venv/bin/python"
BAG="${TETO_DEMO_BAG:-bags/sample}"
RATE="${TETO_DEMO_RATE:-0.25}"
OUT="${TETO_DEMO_OUT:-out}"

echo "== teto_ros demo: bag_player -> tracker_node -> recorder over DDS (domain $ROS_DOMAIN_ID) =="
if [ ! -e "$BAG" ]; then
    echo "sample bag $BAG not found: simulating one (teto simulate)"
    "$PY" -m teto_ros.cli simulate --out "$BAG" --duration 1.5 --no-progress >/dev/null
fi
mkdir -p "$OUT"
rm -rf "$OUT/demo_bag" "$OUT/.recorder_ready"
"$PY" -m teto_ros.cli inspect "$BAG" || true

PIDS=()
cleanup() {
    for pid in "${PIDS[@]}"; do
        if kill -0 "$pid" 2>/dev/null; then kill -INT "$pid" 2>/dev/null || true; fi
    done
}
trap cleanup EXIT

stop() { # PID NAME: SIGINT, wait up to 20 s, report the exit code
    local pid=$1 name=$2 rc=0
    kill -INT "$pid" 2>/dev/null || true
    for _ in $(seq 1 200); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    if kill -0 "$pid" 2>/dev/null; then echo "$name did not stop on SIGINT; killing"; kill -KILL "$pid" || true; fi
    wait "$pid" || rc=$?
    echo "$name exited with $rc"
    return 0
}

echo "-- starting recorder and tracker_node"
"$PY" -m teto_ros.nodes.recorder --ros-args -p out:="$OUT/demo_bag" -p ready_file:="$OUT/.recorder_ready" \
    >"$OUT/recorder.log" 2>&1 &
REC=$!; PIDS+=("$REC")
"$PY" -m teto_ros.nodes.tracker_node --ros-args --params-file config/tracker.yaml \
    -p image_topic:=/camera/image_raw >"$OUT/tracker.log" 2>&1 &
TRK=$!; PIDS+=("$TRK")
for _ in $(seq 1 300); do
    [ -e "$OUT/.recorder_ready" ] && break
    kill -0 "$TRK" 2>/dev/null || { echo "tracker_node died:"; cat "$OUT/tracker.log"; exit 1; }
    kill -0 "$REC" 2>/dev/null || { echo "recorder died:"; cat "$OUT/recorder.log"; exit 1; }
    sleep 0.1
done
[ -e "$OUT/.recorder_ready" ] || { echo "recorder never saw the tracker's topics"; exit 1; }
sleep 1.0  # let the recorder's subscriptions match

echo "-- playing $BAG at rate $RATE"
"$PY" -m teto_ros.nodes.bag_player --ros-args --params-file config/bag_player.yaml \
    -p bag:="$BAG" -p rate:="$RATE" 2>&1 | sed 's/^/   [bag_player] /'
sleep 2.0  # the tracker finishes its last outputs
stop "$TRK" tracker_node
sleep 0.5
stop "$REC" recorder
trap - EXIT
sed 's/^/   [recorder] /' "$OUT/recorder.log" | tail -n 3

echo "-- rendering $OUT/demo.mp4 and scoring against the ground truth"
GT_ARGS=()
[ -e "$BAG/ground_truth.json" ] && GT_ARGS=(--gt "$BAG")
"$PY" -m teto_ros.eval.report "$OUT/demo_bag" "${GT_ARGS[@]}" --video "$OUT/demo.mp4" --json >"$OUT/summary.json"
"$PY" - "$OUT/summary.json" <<'EOF' | tee "$OUT/summary.txt"
import json, sys
from teto_ros.eval.report import format_summary
print(format_summary(json.load(open(sys.argv[1]))))
EOF
echo "== demo done: $OUT/demo.mp4, $OUT/demo_bag, $OUT/summary.txt =="
