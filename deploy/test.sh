#!/usr/bin/env bash
# Run the test suite (sets up .venv first if needed). Arguments go to pytest,
# e.g. `deploy/test.sh -m "not slow"` or `deploy/test.sh tests/unit -x`.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
lead_ensure_venv
cd "$ROOT"
exec "$VENV/bin/python" -m pytest "$@"
