#!/usr/bin/env bash
# Behaviour check for refactoring: the demo with every thread pool at one thread, then the SHA-256 of each
# output that must not change (labels, segmentations, surfaces, tetrahedra, hex mesh, tables, transforms).
# Multi-threaded, ITK's metrics sum in a varying order and Gmsh's parallel HXT meshes differently from run
# to run; one thread each makes two runs of the same code byte-identical, so two commits can be compared:
#   bash scripts/demo_fingerprint.sh /tmp/a > a.txt; (other commit) ...; diff a.txt b.txt
# usage: demo_fingerprint.sh OUT_DIR     (about 3-4 min on an idle machine)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${1:?usage: demo_fingerprint.sh OUT_DIR}"
bash "$ROOT/scripts/venv.sh"
export PYTHONPATH="$ROOT/BrainMeshModule" ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS=1 NUMBA_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 BRAINMESH_THREADS=1 VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow
# os.cpu_count() -> 1: Gmsh's thread count follows it
"$ROOT/.venv/bin/python" -c "
import os, sys
os.cpu_count = lambda: 1
from BrainMeshLib.cli import main
sys.exit(main(['demo', '--quiet', '--out', sys.argv[1]]))" "$OUT" >&2
cd "$OUT"
find . -type f \( -name '*.nii.gz' -o -name '*.seg.nrrd' -o -name '*.nrrd' -o -name '*.vtp' -o -name '*.vtu' \
    -o -name '*.msh' -o -name '*.tsv' -o -name '*.vtk' -o -name '*.obj' -o -name '*.mrk.json' -o -name '*.tfm' \) \
    | LC_ALL=C sort | xargs sha256sum
