#!/bin/bash
# Instructions per classical nearest-hit ray inside the walk (Renderer::walk_avx and what it
# calls), counted by callgrind: free of timing noise, so small changes to the walk or the
# traversal can be compared where wall-clock A/Bs cannot tell them apart. Needs valgrind.
#
#     bash docs/bench/instructions.sh BINARY [PATHS_PER_POSITION]     (default 1000)
#
# Below 11,115 paths per position the paper job deposits into patch-major partials, above into
# frame slabs (`Renderer::trace_range`); compare binaries at the same count.
set -euo pipefail
binary=$1
paths=${2:-1000}
root=$(cd "$(dirname "$0")/../.." && pwd)
work=$(mktemp -d)
valgrind --tool=callgrind --toggle-collect='*Renderer::walk_avx*' --callgrind-out-file="$work/callgrind.out" \
  "$binary" render "$root/scenes/paper/job.toml" --method classical --threads 1 --paths "$paths" \
  --quiet --json --out "$work/out" >/dev/null 2>"$work/valgrind.log"
instructions=$(grep -o 'refs: *[0-9,]*' "$work/valgrind.log" | tr -d ', ' | cut -d: -f2)
rays=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['rays_nearest'])" "$work/out/run.json")
python3 -c "import sys; i, r = int(sys.argv[1]), int(sys.argv[2]); print(f'{i / r:.1f} instructions per ray ({r} rays)')" "$instructions" "$rays"
rm -rf "$work"
