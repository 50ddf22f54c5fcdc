#!/usr/bin/env bash
# Build the report's interactive viewer: NiiVue (npm @niivue/niivue, BSD-2-Clause) bundled by esbuild into one
# classic script (a browser runs no ES module from file://) at Resources/viewer/niivue.iife.js, with its licence.
# A build product (git-ignored), made at set-up from the npm registry; without npm the report keeps its
# static pictures only and says so. Called by scripts/venv.sh; safe to run on its own.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
NIIVUE=0.69.0
ESBUILD=0.25.0
OUT="$ROOT/Resources/viewer"
if [ -f "$OUT/niivue.iife.js" ] && [ "$(cat "$OUT/VERSION" 2>/dev/null)" = "niivue $NIIVUE esbuild $ESBUILD" ]; then
    exit 0
fi
if ! command -v npm >/dev/null 2>&1; then
    echo "[setup] npm not found: report.html will have no interactive viewer (install Node.js and npm, then run scripts/viewer_bundle.sh)" >&2
    exit 0
fi
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
echo "[setup] building the report viewer (NiiVue $NIIVUE)" >&2
npm install --silent --no-audit --no-fund --prefix "$WORK" "@niivue/niivue@$NIIVUE" "esbuild@$ESBUILD" >&2
echo 'export * from "@niivue/niivue";' > "$WORK/entry.js"
mkdir -p "$OUT"
"$WORK/node_modules/.bin/esbuild" "$WORK/entry.js" --bundle --format=iife --global-name=niivue --minify \
    --log-level=error --outfile="$OUT/niivue.iife.js.tmp"
mv "$OUT/niivue.iife.js.tmp" "$OUT/niivue.iife.js"
# the package ships no licence file: its package.json names the licence and the project
node -e 'const p = require(process.argv[1]); console.log(`${p.name} ${p.version}: ${p.license} licence, ${p.homepage || (p.repository && p.repository.url) || ""}`)' \
    "$WORK/node_modules/@niivue/niivue/package.json" > "$OUT/NIIVUE_LICENSE"
echo "niivue $NIIVUE esbuild $ESBUILD" > "$OUT/VERSION"
