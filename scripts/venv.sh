# Sourced by run-tests.sh and run-demo.sh: creates ./.venv on first use (pip only), compiles the
# kernels into the user's kernel cache (compile_kernels), activates the venv and confines ROS 2
# discovery to this machine with a domain id of this run's own. Where ../shared/vendor/ros2-jazzy
# exists (CI, the developers' machines) the ros2 CLI and launch from its sources go in too.
# WALKER_VENV names another venv; WALKER_CONSTRAINTS a pip constraints file for it (CI's Ubuntu 24.04
# pass: constraints/ubuntu-24.04.txt).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${WALKER_VENV:-$ROOT/.venv}"
VENDOR="$ROOT/../shared/vendor/ros2-jazzy"
CONSTRAINTS=()
if [ -n "${WALKER_CONSTRAINTS:-}" ]; then
    [ -f "$WALKER_CONSTRAINTS" ] || { echo "[setup] WALKER_CONSTRAINTS: no file $WALKER_CONSTRAINTS" >&2; exit 2; }
    CONSTRAINTS=(-c "$(cd "$(dirname "$WALKER_CONSTRAINTS")" && pwd)/$(basename "$WALKER_CONSTRAINTS")")
fi
STAMP="$VENV/.installed-$({ cat "$ROOT/requirements.txt" "$ROOT/requirements-test.txt" "$ROOT/setup.py"
                            [ -n "${WALKER_CONSTRAINTS:-}" ] && cat "$WALKER_CONSTRAINTS"
                            [ -d "$VENDOR" ] && echo vendor; true; } | sha1sum | cut -c1-12)"
if [ ! -f "$STAMP" ]; then
    echo "[setup] creating $VENV (first run only, about a minute; log: $VENV/install.log)" >&2
    python3 -m venv "$VENV"
    {
        "$VENV/bin/python" -m pip install --upgrade pip &&
        "$VENV/bin/python" -m pip install "${CONSTRAINTS[@]}" -r "$ROOT/requirements-test.txt" &&
        "$VENV/bin/python" -m pip install --no-deps -e "$ROOT" &&
        if [ -d "$VENDOR" ]; then  # the recipe of its README
            "$VENV/bin/python" -m pip install pyyaml osrf-pycommon lark psutil packaging importlib-metadata &&
            "$VENV/bin/python" -m pip install --no-deps "$VENDOR"/{rosidl_runtime_py,ros2cli,ros2pkg,ros2run,ros2topic} \
                "$VENDOR"/{ros2param,ros2node,ros2service,ros2lifecycle,launch,launch_xml,launch_yaml,launch_ros} \
                "$VENDOR"/{ros2launch,composition_interfaces_stub}
        fi
    } > "$VENV/install.log" 2>&1 || { tail -20 "$VENV/install.log" >&2; echo "[setup] pip failed" >&2; exit 1; }
    "$VENV/bin/python" -c "import rclpy, numpy, scipy, can, cantools, rosbags, walker_dynamics" \
        || { echo "[setup] installation into $VENV is broken, see $VENV/install.log" >&2; exit 1; }
fi
# shellcheck disable=SC1091
source "$VENV/bin/activate"
export AMENT_PREFIX_PATH="$VIRTUAL_ENV"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( (RANDOM % 100) + 1 ))}"
if [ ! -f "$STAMP" ]; then
    compile_kernels || { echo "[setup] compile_kernels failed" >&2; exit 1; }
    touch "$STAMP"
fi
