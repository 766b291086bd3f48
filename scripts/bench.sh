#!/usr/bin/env bash
# Benchmarks, printed and never asserted: compute cost of the control and physics
# steps (wall time and exact instruction counts from callgrind) and how much faster
# than real time the in-process landing runs.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet --bins --example step_cost
cargo build --release --quiet -p incline-estimator --example estimator_cost
bin=target/release/incline
out=$(mktemp -d)

echo "-- compute cost (wall clock; clock read is the baseline)"
target/release/examples/step_cost | tee "$out/step.json"

if command -v valgrind >/dev/null 2>&1; then
  echo "-- instruction counts (callgrind, deterministic)"
  count() { # function-pattern calls
    valgrind --tool=callgrind --callgrind-out-file="$out/cg" --toggle-collect="$1" \
      target/release/examples/step_cost --no-timing 2>&1 | sed -n 's/.*Collected : \([0-9]*\).*/\1/p'
  }
  c=$(count 'incline_controller::mission::Controller::step')
  p=$(count 'incline_sim::plant::Plant::step')
  python3 - "$c" "$p" "$out/step.json" <<'PY'
import json, sys
c, p = int(sys.argv[1]), int(sys.argv[2])
s = json.load(open(sys.argv[3]))
print(f"controller step: {c / s['controller_steps']:.0f} instructions/step")
print(f"physics step:    {p / s['physics_steps']:.0f} instructions/step")
PY
  # The estimator as a landing drives it: 500 Hz IMU with estimate() after each, 120 Hz
  # mocap released 5 ms after capture (docs/design.md §5).
  est=target/release/examples/estimator_cost
  "$est" 5000 stream --no-timing | tail -1 > "$out/est.json"
  ecount() {
    valgrind --tool=callgrind --callgrind-out-file="$out/cg" --toggle-collect="$1" \
      "$est" 5000 stream --no-timing 2>&1 | sed -n 's/.*Collected : \([0-9]*\).*/\1/p'
  }
  ei=$(ecount 'estimator_cost::imu_once')
  em=$(ecount 'estimator_cost::mocap_once')
  ee=$(ecount 'estimator_cost::estimate_once')
  python3 - "$ei" "$em" "$ee" "$out/est.json" <<'PY'
import json, sys
i, m, e = (int(x) for x in sys.argv[1:4])
s = json.load(open(sys.argv[4]))
print(f"estimator:       {i / s['imu_samples']:.0f} instructions per IMU sample (on_imu) + "
      f"{e / s['estimates']:.0f} (estimate), {m / s['mocap_frames']:.0f} per mocap frame (on_mocap)")
PY
else
  echo "valgrind not installed: no instruction counts"
fi

echo "-- allocations in the DDS bridge's loop (rustdds; the other loops are asserted allocation-free but iceoryx2's one Rc per publish)"
cargo run --release --quiet -p incline-bridge --features dds --example dds_alloc || echo "dds_alloc failed"

echo "-- closed loop speed (incline sim --scenario landing, 5 runs)"
for i in 1 2 3 4 5; do
  "$bin" sim --report "$out/r$i.json" >/dev/null
done
python3 - "$out" <<'PY'
import json, sys, statistics
rs = [json.load(open(f"{sys.argv[1]}/r{i}.json")) for i in range(1, 6)]
f = sorted(r["realtime_factor"] for r in rs)
print(f"simulated {rs[0]['sim_time_s']:.2f} s per run; real-time factor median {statistics.median(f):.0f}x, best {f[-1]:.0f}x, worst {f[0]:.0f}x")
PY
python3 - "$out/step.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
c, k = s["controller_step_ns"], s["clock_read_ns"]
print(f"controller step p50 {c['p50']} ns = {c['p50'] / 2e6 * 100:.3f}% of the 2 ms period; "
      f"{c['p50'] / max(k['p50'], 1):.0f}x the clock read ({k['p50']} ns); aim < 2000 ns")
PY
echo "-- real-time stack (incline up --plant shm --scenario landing): loop timing against the timer baseline"
if "$bin" up --plant shm --scenario landing --report "$out/up.json"; then
  echo "incline up: landing succeeded"
else
  echo "incline up: landing FAILED (exit $?); tests/up.rs asserts it, the benchmark only reports"
fi
echo "-- the same landing over the wire (incline up --plant wire, up's default: emulate + fly)"
if "$bin" up --plant wire --scenario landing --report "$out/up-wire.json" >"$out/up-wire.log" 2>&1; then
  echo "incline up --plant wire: landing succeeded"
else
  echo "incline up --plant wire: landing FAILED (exit $?); tests/up_wire.rs asserts it, the benchmark only reports"
fi
python3 - "$out/up.json" "$out/up-wire.json" <<'PY'
import json, sys
def lat(path):
    try:
        return json.load(open(path))["latency_us"]["imu_to_motor_frame"]
    except (OSError, KeyError, ValueError):
        return None
shm, wire = lat(sys.argv[1]), lat(sys.argv[2])
print("IMU sample -> motor frame leaving the bridge (us)   p50      p99    p99.9")
for name, l in (("shm plant (latency floor)", shm), ("wire plant (emulate + fly)", wire)):
    if l:
        print(f"  {name:<30} {l['p50']:8.1f} {l['p99']:8.1f} {l['p999']:8.1f}")
    else:
        print(f"  {name:<30} (no figures)")
if shm and wire:
    print(f"  wire / shm: x{wire['p50'] / shm['p50']:.2f} p50, x{wire['p99'] / shm['p99']:.2f} p99")
PY
echo "-- timing benchmark (incline bench --duration 20): loops against the timer baseline of the same run"
# The only asserted part: the bench exits non-zero on gross failure alone (a loop
# below 80% of its rate or without samples, a process died), never on percentiles.
status=0
timeout 120 "$bin" bench --duration 20 --report "$out/bench.json" || status=$?
rm -rf "$out"
if [ "$status" -ne 0 ]; then
  echo "incline bench: GROSS FAILURE (exit $status)"
  exit "$status"
fi
