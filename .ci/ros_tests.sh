#!/usr/bin/env bash
# The ROS 2 tests, in their own virtual environment (.venv-ros).
#
# The ROS wheels (ros-rclpy & co, from PyPI) add a start-up hook to the environment they
# are installed in, so they never go into the main .venv.  This script creates
# .venv-ros (once; reused while its stamp matches), installs the wheels and vibalign
# into it, confines DDS discovery to this machine with a random domain id, and runs
# tests_ros/.  Called by .ci/run as its second step; runs standalone too.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv-ros
ROS_PKGS=("ros-rclpy[fastrtps]>=9.1,<10" "ros-sensor-msgs>=5.5,<6" "ros-std-msgs>=5.5,<6" "ros-geometry-msgs>=5.5,<6" "ros-std-srvs>=5.5,<6")
STAMP="$VENV/.vibalign-ros-stamp"
WANT="$(printf '%s\n' "${ROS_PKGS[@]}" | sha1sum | cut -c1-12)-$(sha1sum pyproject.toml | cut -c1-12)"

pick_python() {
    # the wheels are built for CPython 3.11 and 3.12 (checked with `pip index versions`)
    for py in "${VIBALIGN_ROS_PYTHON:-}" python3.11 python3.12; do
        [ -n "$py" ] || continue
        if command -v "$py" >/dev/null 2>&1; then echo "$py"; return 0; fi
    done
    return 1
}

if [ ! -x "$VENV/bin/python" ] || [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
    PY="$(pick_python)" || { echo "ros_tests: no python3.11/3.12 found" >&2; exit 1; }
    echo "ros_tests: creating $VENV with $PY"
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q "${ROS_PKGS[@]}"
    "$VENV/bin/python" -m pip install -q -e . "pytest>=8,<10" "pytest-timeout>=2,<3"
    echo "$WANT" > "$STAMP"
fi

# loopback only, on a domain no other run on this machine is likely to share
export ROS_LOCALHOST_ONLY=1
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
echo "ros_tests: ROS_DOMAIN_ID=$ROS_DOMAIN_ID RMW_IMPLEMENTATION=$RMW_IMPLEMENTATION"

"$VENV/bin/python" -c "import rclpy, sensor_msgs.msg, std_msgs.msg, geometry_msgs.msg, std_srvs.srv"
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests_ros "$@"
