#!/usr/bin/env bash
# Set up (idempotent, quick when already done), then the main job: evaluate SRDP from its shipped
# checkpoints on both tasks under the paper protocol (3 groups x 8 trials each), one episode
# process per core (at most 8). Extra arguments go to srdp_bench.eval and win over these
# (`bash scripts/main.sh --policy expert` evaluates the scripted expert instead).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
cores="$(nproc 2>/dev/null || echo 1)"
workers=$(( cores < 8 ? cores : 8 ))
exec .venv/bin/python -m srdp_bench.eval --policy srdp --task all --workers "$workers" "$@"
