#!/usr/bin/env bash
# The core on 3D Slicer 5.10's bundled library versions: a Python 3.12 venv (.venv-slicer/) with
# Slicer's numpy, scipy, vtk and SimpleITK, Resources/slicer-requirements.txt installed beside them
# (they must not move), the project without its own dependency resolution, then a 4 mm phantom
# through compartments and surfaces; vessels must be refused in one line (exit 2) without VMTK.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv-slicer"
# Slicer 5.10's own versions (its python-real's site-packages)
HOST_PINS=(numpy==2.0.2 scipy==1.13.1 vtk==9.5.2 SimpleITK==2.5.2)
started=$(date +%s)
say() { echo "[slicer-env] $(( $(date +%s) - started )) s: $*" >&2; }

PY=""
if command -v pyenv >/dev/null 2>&1 && [ -x "$(pyenv root)/versions/3.12.1/bin/python3" ]; then
    PY="$(pyenv root)/versions/3.12.1/bin/python3"
elif command -v python3.12 >/dev/null 2>&1; then
    PY="$(command -v python3.12)"
else
    say "no Python 3.12 (pyenv 3.12.1 or python3.12 on PATH)"; exit 2
fi

STAMP="$VENV/.installed"
WANT="$(cat "$ROOT/Resources/slicer-requirements.txt" "$ROOT/Resources/slicer-requirements-nodeps.txt" "$0" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
    say "creating $VENV with $PY and Slicer 5.10's ${HOST_PINS[*]}"
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    PIP=("$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-compile)
    "${PIP[@]}" "${HOST_PINS[@]}"
    # the modules' install step: the list, the host's versions as constraints (BrainMeshLib.slicer.install)
    CONSTRAINTS="$VENV/host-constraints.txt"
    printf '%s\n' "${HOST_PINS[@]}" > "$CONSTRAINTS"
    say "installing Resources/slicer-requirements.txt beside them"
    "${PIP[@]}" -r "$ROOT/Resources/slicer-requirements.txt" -c "$CONSTRAINTS"
    "${PIP[@]}" --no-deps -r "$ROOT/Resources/slicer-requirements-nodeps.txt"
    "${PIP[@]}" --no-deps -e "$ROOT"
    echo "$WANT" > "$STAMP"
fi

say "checking that Slicer's versions did not move and the set is consistent"
# the project itself was installed without its dependencies: its own missing vmtk and mmgpy are expected,
# and dask and pybids (brainmesh bids only: the modules run no cohort);
# so are the requirements of the data-only packages of slicer-requirements-nodeps.txt (never imported)
bare="$(grep -v -E '^\s*(#|$)' "$ROOT/Resources/slicer-requirements-nodeps.txt" | sed -E 's/[<>=!~ ].*//' | paste -sd '|' -)"
broken="$("$VENV/bin/python" -m pip check 2>&1 | grep -v -E "^(brainmesh [^ ]+ requires (vmtk|mmgpy|dask|pybids),|(${bare}) [^ ]+ requires |No broken requirements)" || true)"
if [ -n "$broken" ]; then say "pip check: $broken"; exit 1; fi
"$VENV/bin/python" - "${HOST_PINS[@]}" <<'PYEOF'
import sys
from importlib.metadata import version
wrong = [f"{pin.split('==')[0]} {version(pin.split('==')[0])} (Slicer has {pin.split('==')[1]})"
         for pin in sys.argv[1:] if version(pin.split("==")[0]) != pin.split("==")[1]]
if wrong:
    sys.exit("[slicer-env] the install moved Slicer's libraries: " + ", ".join(wrong))
import importlib.util
if importlib.util.find_spec("vmtk") is not None:
    sys.exit("[slicer-env] vmtk is installed: inside Slicer it comes from SlicerVMTK only")
print("[slicer-env] numpy, scipy, vtk, SimpleITK at Slicer 5.10's versions; no vmtk", file=sys.stderr)
PYEOF

WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
BM="$VENV/bin/brainmesh"
say "4 mm phantom -> compartments -> surfaces"
"$BM" phantom --quiet --out "$WORK/phantom" --spacing 4
"$BM" compartments --quiet --t1 "$WORK/phantom/T1.nii.gz" --t2 "$WORK/phantom/T2.nii.gz" --out "$WORK/out"
"$BM" surfaces --quiet --labels "$WORK/out/labels.nii.gz" --out "$WORK/out"
for f in labels.nii.gz surfaces/scalp.vtp surfaces/white_matter.vtp; do
    [ -s "$WORK/out/$f" ] || { say "missing result $f"; exit 1; }
done
# the learned brain extraction ran on Slicer's numpy (ONNX Runtime and deepbet's weights installed)
grep -q '"brain_extraction": "learned' "$WORK/out/quality.json" \
    || { say "the learned brain extraction did not run: $(grep brain_extraction "$WORK/out/quality.json")"; exit 1; }
say "vessels without VMTK must be refused in one line with exit 2"
set +e
"$BM" vessels --mra "$WORK/phantom/MRA.nii.gz" --out "$WORK/vessels" 2> "$WORK/vessels.err"
code=$?
set -e
if [ "$code" != 2 ] || [ "$(wc -l < "$WORK/vessels.err")" != 1 ] || ! grep -q SlicerVMTK "$WORK/vessels.err"; then
    say "vessels without VMTK: exit $code, stderr:"; cat "$WORK/vessels.err" >&2; exit 1
fi
if [ -e "$WORK/vessels" ] && [ -n "$(ls -A "$WORK/vessels")" ]; then
    say "vessels without VMTK wrote files"; ls -R "$WORK/vessels" >&2; exit 1
fi
say "refused: $(cat "$WORK/vessels.err")"
say "passed"
