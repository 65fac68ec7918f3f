# Sourced by deploy/*.sh: make sure .venv exists and matches pyproject.toml.
# Creates it on first use (torch==2.13.0 first: on these machines that is a
# CPU wheel on disk, any other torch request downloads a CUDA build), then
# `pip install -e .[dev]`; re-installs only when pyproject.toml changed.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${LEAD_VENV:-$ROOT/.venv}"
PYTHON_BIN="${PYTHON:-python3}"

lead_ensure_venv() {
  local stamp="$VENV/.lead-pyproject.sha256" want
  want="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
  if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON_BIN" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
      echo "deploy: Python 3.11+ is required ($PYTHON_BIN is $("$PYTHON_BIN" -V 2>&1))" >&2
      return 1
    }
    echo "deploy: creating $VENV" >&2
    "$PYTHON_BIN" -m venv "$VENV"
  fi
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "deploy: installing dependencies into $VENV" >&2
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "torch==2.13.0"
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -e "$ROOT[dev]"
    echo "$want" >"$stamp"
  fi
}
