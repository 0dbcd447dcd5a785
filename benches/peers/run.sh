#!/usr/bin/env bash
# Side by side with the Python peers (issue 11), in one run on this machine:
#   benches/peers/run.sh [--quick] [OUTDIR]
# Builds the tool, makes a venv in the output folder, installs the peers from the package
# registry (pip install wlsqm numpy scipy; if that fails, says so and goes on with what it has),
# and prints the table (also written to OUTDIR/peers.md). About 2 minutes; --quick: 20 s.
set -euo pipefail
quick=""
if [[ "${1:-}" == "--quick" ]]; then quick="--quick"; shift; fi
out="${1:-${TMPDIR:-/tmp}/aniso-particles-peers}"
mkdir -p "$out"
echo "output folder: $out"
here="$(cd "$(dirname "$0")/../.." && pwd)"
(cd "$here" && cargo build --release --quiet --bin aniso-particles)
venv="$out/venv"
[[ -x "$venv/bin/python" ]] || python3 -m venv "$venv"
if ! "$venv/bin/pip" install --quiet wlsqm numpy scipy; then
    echo "pip could not install all of wlsqm, numpy, scipy: the table lacks what is missing"
    "$venv/bin/pip" install --quiet numpy scipy || true
fi
"$venv/bin/python" "$here/benches/peers/peers.py" "$here/target/release/aniso-particles" "$out" $quick
