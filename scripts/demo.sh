#!/usr/bin/env bash
# Placeholder until the workflow issue lands: there is no end-to-end demo job yet.
# It says so and shows that the installed command works; it runs nothing else.
set -euo pipefail
cd "$(dirname "$0")/.."
echo "demo: the end-to-end workflow has not landed yet; only the slamperf command exists."
.venv/bin/slamperf --help
