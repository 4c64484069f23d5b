#!/usr/bin/env bash
# Idempotent set-up of srdp-bench on a fresh machine (or a re-run on a set-up one):
#   1. create .venv with python3.11 if it is missing;
#   2. pip: upgrade pip, install the pinned CPU torch first (so no loose requirement can pull a
#      CUDA build), then the package itself in editable mode with its test extras;
#   3. install a CPU Vulkan device (Mesa lavapipe) via scripts/install-vulkan.sh; without one,
#      rendering tests skip.
# Step 2 is skipped when .venv holds a stamp matching the hash of pyproject.toml and the package
# is still installed, so a re-run takes a few seconds. Any pip failure stops the script (exit != 0).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

say() { echo "setup: $*"; }
die() { echo "setup: ERROR: $*" >&2; exit 1; }

venv=.venv
py="$venv/bin/python"
stamp="$venv/.srdp-bench-setup-stamp"

if [ ! -x "$py" ]; then
  command -v python3.11 >/dev/null 2>&1 || die "python3.11 not found on PATH"
  say "creating $venv (python3.11 -m venv)"
  python3.11 -m venv "$venv" || die "could not create $venv"
fi

want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
have="$(cat "$stamp" 2>/dev/null || true)"
if [ "$have" = "$want" ] && "$py" -I -c 'import importlib.metadata as m; m.version("srdp-bench")' 2>/dev/null; then
  say "python packages up to date (stamp matches pyproject.toml)"
else
  rm -f "$stamp"
  # The torch pin is read from pyproject.toml so that there is a single source of truth.
  torch_req="$("$py" - <<'EOF'
import re, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
pins = [d.replace(" ", "") for d in deps if re.match(r"\s*torch\s*==", d)]
print(pins[0] if pins else "")
EOF
)"
  [ -n "$torch_req" ] || die "pyproject.toml must pin torch exactly (torch==X.Y.Z)"
  say "upgrading pip"
  "$py" -m pip install -qq --upgrade pip || die "pip upgrade failed"
  say "installing $torch_req (first, so no CUDA build is pulled in)"
  "$py" -m pip install -qq "$torch_req" || die "pip install $torch_req failed"
  say "installing srdp-bench in editable mode with test extras"
  "$py" -m pip install -qq -e '.[test]' || die "pip install -e '.[test]' failed"
  echo "$want" > "$stamp"
  say "python packages installed"
fi

if bash scripts/install-vulkan.sh; then
  say "Vulkan device present"
else
  echo "no Vulkan device: rendering tests will skip"
fi
