#!/usr/bin/env bash
# The test command: installs what the tests need beside the Rust toolchain (pymavlink
# and mcap for Python, the independent implementations the tests check against), then
# runs the whole workspace's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 scripts/python_deps.py
exec cargo test --workspace --release "$@"
