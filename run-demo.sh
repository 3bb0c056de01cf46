#!/usr/bin/env bash
# Sets up ./.venv on first use, then runs the hardware-free demo (extra arguments go to it).
source "$(dirname "$0")/scripts/venv.sh"
cd "$ROOT"
exec python -m walker_dynamics.tools.demo.demo "$@"
