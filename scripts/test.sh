#!/usr/bin/env bash
# The README's second command: set up .venv/ and run the pytest suite.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/venv.sh"
cd "$ROOT"
# one worker per core; most stages are single-threaded, so two workers on two cores halve the wall time
# --quick: the fast lane, unit tests on small inputs (Testing/conftest.py marks the end-to-end
# modules "e2e"; realdata tests read full-size volumes)
# --slow-lane: the rest (what --quick leaves out); both together are the whole suite
if [ "${1:-}" = "--quick" ]; then
    shift
    set -- -m "not e2e and not realdata and not slow" "$@"
elif [ "${1:-}" = "--slow-lane" ]; then
    shift
    set -- -m "e2e or realdata or slow" "$@"
fi
# --dist loadgroup: each test file on one worker (its module fixtures computed once), and the files
# sharing a costly run on the same worker (Testing/conftest.py SHARED_WORKER)
exec "$ROOT/.venv/bin/python" -m pytest -q -rs -n auto --dist loadgroup "$@"
