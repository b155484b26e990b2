#!/usr/bin/env bash
# The main job: set up, then generate the synthetic world and evaluate the reference agents on it.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
exec vlndist quickstart "$@"
