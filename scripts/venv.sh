# Sourced by run-tests.sh and run-demo.sh: creates ./.venv on first use (pip only), activates it
# and confines ROS 2 discovery to this machine with a domain id of this run's own.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${WALKER_VENV:-$ROOT/.venv}"
STAMP="$VENV/.installed-$(cat "$ROOT/requirements.txt" "$ROOT/requirements-test.txt" "$ROOT/setup.py" | sha1sum | cut -c1-12)"
if [ ! -f "$STAMP" ]; then
    echo "[setup] creating $VENV (first run only, about a minute; log: $VENV/install.log)" >&2
    python3 -m venv "$VENV"
    {
        "$VENV/bin/python" -m pip install --upgrade pip &&
        "$VENV/bin/python" -m pip install -r "$ROOT/requirements-test.txt" &&
        "$VENV/bin/python" -m pip install --no-deps -e "$ROOT"
    } > "$VENV/install.log" 2>&1 || { tail -20 "$VENV/install.log" >&2; echo "[setup] pip failed" >&2; exit 1; }
    "$VENV/bin/python" -c "import rclpy, numpy, scipy, can, cantools, rosbags, walker_dynamics" \
        || { echo "[setup] installation into $VENV is broken, see $VENV/install.log" >&2; exit 1; }
    touch "$STAMP"
fi
# shellcheck disable=SC1091
source "$VENV/bin/activate"
export AMENT_PREFIX_PATH="$VIRTUAL_ENV"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}"
