#!/usr/bin/env bash
# Sets up ./.venv on first use, then runs the whole test suite (extra arguments go to pytest).
source "$(dirname "$0")/scripts/venv.sh"
cd "$ROOT"
exec python -m pytest "$@"
