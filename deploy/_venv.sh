# Sourced by deploy/*.sh: make sure .venv exists and matches pyproject.toml.
# Creates it on first use (torch==2.13.0 first: on these machines that is a
# CPU wheel on disk, any other torch request downloads a CUDA build), then
# `pip install -e .[dev]` with the exact versions of deploy/constraints.txt
# (also for the build backend); re-installs only when either file changed.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${LEAD_VENV:-$ROOT/.venv}"
PYTHON_BIN="${PYTHON:-python3}"
CONSTRAINTS="$ROOT/deploy/constraints.txt"

_lead_venv_missing() {
  # Debian and Ubuntu ship `venv` without ensurepip unless python3-venv is installed
  local version
  version="$("$PYTHON_BIN" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
  echo "deploy: $PYTHON_BIN cannot create a virtual environment (no venv/ensurepip)." >&2
  echo "deploy: install it, e.g. \`apt-get install python$version-venv\` (or python3-venv)," >&2
  echo "deploy: or point PYTHON at a Python 3.11+ that has it, then run this again." >&2
}

lead_ensure_venv() {
  local stamp="$VENV/.lead-pyproject.sha256" want
  want="$(cat "$ROOT/pyproject.toml" "$CONSTRAINTS" | sha256sum | cut -d' ' -f1)"
  if [ -x "$VENV/bin/python" ] && ! "$VENV/bin/python" -m pip --version >/dev/null 2>&1; then
    echo "deploy: $VENV has no pip: it was made without python3-venv; remove it" >&2
    _lead_venv_missing
    return 1
  fi
  if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON_BIN" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
      echo "deploy: Python 3.11+ is required ($PYTHON_BIN is $("$PYTHON_BIN" -V 2>&1))" >&2
      return 1
    }
    "$PYTHON_BIN" -c 'import ensurepip, venv' 2>/dev/null || {
      _lead_venv_missing
      return 1
    }
    echo "deploy: creating $VENV" >&2
    "$PYTHON_BIN" -m venv "$VENV" || {
      _lead_venv_missing
      echo "deploy: remove the half-made $VENV before the next try" >&2
      return 1
    }
  fi
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "deploy: installing dependencies into $VENV" >&2
    PIP_CONSTRAINT="$CONSTRAINTS" "$VENV/bin/python" -m pip install --quiet \
      --disable-pip-version-check "torch==2.13.0" || return 1
    PIP_CONSTRAINT="$CONSTRAINTS" "$VENV/bin/python" -m pip install --quiet \
      --disable-pip-version-check -e "$ROOT[dev]" || return 1
    echo "$want" >"$stamp"
  fi
}
