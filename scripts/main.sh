#!/usr/bin/env bash
# Set up (idempotent, quick when already done), then the main job: evaluate the scripted expert on
# both tasks under the paper protocol (3 groups x 8 trials each). Extra arguments go to srdp_bench.eval.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/setup.sh
exec .venv/bin/python -m srdp_bench.eval --policy expert --task all "$@"
