#!/usr/bin/env bash
# dtrack's two commands on a fresh machine:
#   bash run.sh demo   set up .venv if needed, simulate the default case, track it
#   bash run.sh test   set up .venv if needed, run the whole test suite
set -euo pipefail
cd "$(dirname "$0")"

setup() {
    local py
    py=$(command -v python3.11 || command -v python3)
    if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
        echo "dtrack needs Python 3.11 or newer; found $("$py" --version)" >&2
        exit 1
    fi
    if [ ! -x .venv/bin/python ]; then
        "$py" -m venv .venv
    fi
    # Reinstall only when the declared dependencies change.
    local stamp=.venv/.dtrack-installed
    if [ ! -f "$stamp" ] || ! cmp -s pyproject.toml "$stamp"; then
        .venv/bin/python -m pip install -q --upgrade pip
        .venv/bin/python -m pip install -q -e '.[test]'
        cp pyproject.toml "$stamp"
    fi
}

case "${1:-}" in
    demo)
        setup
        exec .venv/bin/python scripts/demo.py "${@:2}"
        ;;
    test)
        setup
        exec .venv/bin/python -m pytest -q "${@:2}"
        ;;
    *)
        echo "usage: bash run.sh demo|test [args]" >&2
        exit 2
        ;;
esac
