#!/usr/bin/env bash
# Fresh machine to demo: bootstrap .venv, then `fieldgraph demo` on the built-in synthetic orchard.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/fieldgraph demo "$@"
