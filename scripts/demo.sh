#!/usr/bin/env bash
# teto_ros demo (first version: set-up check and what exists). The demo owner replaces the
# body with the real demo: `teto inspect bags/<sample>` and a rendered video under out/.
# Called by `make demo` after scripts/setup.sh, with install/teto_env.sh sourced.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
if [ -z "${TETO_ROS_ROOT:-}" ]; then
    bash scripts/setup.sh
    # shellcheck disable=SC1091
    source install/teto_env.sh
fi
echo "== teto_ros demo (placeholder) =="
echo "-- environment"
python -c 'import rclpy, event_camera_msgs.msg as m; print("rclpy OK, event_camera_msgs OK:", m.EventPacket.__name__)'
echo "-- installed executables (ros2 run teto_ros <exe>)"
ls -1 install/lib/teto_ros
echo "-- teto subcommands"
teto --help | sed -n '/COMMAND/,$p' | head -30 || true
echo "-- sample bags"
if compgen -G "bags/*" >/dev/null; then
    for b in bags/*; do
        echo "$b"
        if teto --help 2>/dev/null | grep -q '\binspect\b'; then teto inspect "$b" || true; fi
    done
else
    echo "(none yet: bags/ is filled by 'teto simulate')"
fi
mkdir -p out
echo "-- out/: $(ls out | wc -l) files"
