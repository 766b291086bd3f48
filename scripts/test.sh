#!/usr/bin/env bash
# The test command: installs what the tests need beside the Rust toolchain (pymavlink
# and mcap for Python, the independent implementations the tests check against), then
# runs the whole workspace's tests and sums up every test binary's result.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 scripts/python_deps.py
log=$(mktemp)
trap 'rm -f "$log"' EXIT
set +e
cargo test --workspace --release "$@" 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
set -e
summary=$(python3 - "$log" <<'PY'
import re, sys
passed = failed = ignored = 0
for line in open(sys.argv[1], errors="replace"):
    m = re.match(r"test result: \w+\. (\d+) passed; (\d+) failed; (\d+) ignored", line)
    if m:
        passed += int(m[1]); failed += int(m[2]); ignored += int(m[3])
print(f"tests: {passed} passed, {failed} failed, {ignored} skipped")
PY
)
echo "$summary"
if [ -n "${INCLINE_TEST_SUMMARY:-}" ]; then echo "$summary" > "$INCLINE_TEST_SUMMARY"; fi
exit "$status"
