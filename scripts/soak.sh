#!/usr/bin/env bash
# Real-time soak of the tethered hover (issue 8; not run in CI): `incline up` holds the
# hover for DURATION seconds (default 600, at most 600: the longest hover) while this samples every process's resident
# set (/proc/<pid>/status VmRSS) every INTERVAL seconds (default 5), then prints the
# RSS growth per process (after a 60 s warm-up) and the report's message counters.
# Usage: scripts/soak.sh [DURATION_S] [INTERVAL_S]   (BIN=path/to/incline to skip the build)
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-600}
interval=${2:-5}
if [ -z "${BIN:-}" ]; then
  cargo build --quiet --bins
  BIN=target/debug/incline
fi
out=$(mktemp -d)
log=$out/up.log
"$BIN" up --plant shm --set controller.hover_before_s=600 --duration "$duration" \
  --report "$out/report.json" >"$log" 2>&1 &
up=$!
for _ in $(seq 1 300); do grep -q "incline up: run " "$log" && break; sleep 0.1; done
pids=$(sed -n 's/^incline up: run [^:]*: //p' "$log" | head -1 | tr ',' '\n' | awk '{print $1 "=" $3}')
echo "soak: $duration s, RSS every $interval s; $(echo $pids | tr '\n' ' ')"
echo "t_s $(for p in $pids; do printf '%s ' "${p%%=*}"; done)" >"$out/rss.txt"
t0=$(date +%s)
while kill -0 "$up" 2>/dev/null; do
  line="$(( $(date +%s) - t0 ))"
  for p in $pids; do
    kb=$(awk '/^VmRSS/ {print $2}' "/proc/${p#*=}/status" 2>/dev/null || true)
    line="$line ${kb:-NA}"
  done
  echo "$line" >>"$out/rss.txt"
  sleep "$interval"
done
wait "$up" || true
grep -v '^\[' "$log" | head -20
python3 - "$out/rss.txt" "$out/report.json" <<'PY'
import json, sys
rows = [l.split() for l in open(sys.argv[1])]
names, data = rows[0][1:], [r for r in rows[1:] if "NA" not in r]
print("RSS kB           at 60 s      last       max   growth after 60 s")
for i, n in enumerate(names):
    col = [(int(r[0]), int(r[i + 1])) for r in data]
    warm = next((kb for t, kb in col if t >= 60), col[0][1])
    last, mx = col[-1][1], max(kb for _, kb in col)
    print(f"  {n:<12} {warm:>10} {last:>9} {mx:>9} {last - warm:>+10} kB ({len(col)} samples)")
r = json.load(open(sys.argv[2]))
print(f"ended {r['ended']}, mission time {r['sim_time_s']:.1f} s, failures {r['failures']}")
for proc, c in r["counters"].items():
    keys = [k for k in c if any(w in k for w in ("received", "missed", "published", "sent", "dropped", "lost", "stale", "failsafe", "errors"))]
    print(f"  {proc}: " + ", ".join(f"{k} {c[k]}" for k in sorted(keys)))
PY
echo "soak files in $out"
