#!/usr/bin/env bash
# Chaos soak (issue 18): a tethered hover through `incline up` for DURATION_S seconds,
# then the landing, while a schedule seeded by SEED injects faults during the hover:
#   kill9 estimator|controller|bridge
#                               (the launcher must detect the death and restart it; a
#                                restarted bridge resumes only while PX4 is still armed
#                                in OFFBOARD, within its COM_OF_LOSS_T)
#   stop  estimator|controller  (SIGSTOP, then SIGCONT: a stall; the estimator for
#                                0.08 s, inside the controller's 0.1 s hold of its last
#                                command — a longer estimator stall stops the rotors by
#                                design, src/nodes/controller.rs HOLD_ON_STALE — the
#                                controller for 0.3 s, inside PX4's COM_OF_LOSS_T)
#   flood                       (200 garbage datagrams at the bridge's UDP port from
#                                another socket: the bridge listens (`udpin:`, the
#                                stand-in sends to it) and is locked to the stand-in's
#                                source, so it drops and counts every other source's)
#   mocap                       (a 0.2 s motion-capture dropout, sim.sensors.mocap_dropouts_s)
# At the end: a table of faults injected / detected / recovered and what was lost,
# the landing, the RSS of the processes that live through the run (first vs last
# sample), and the files left behind (the run directory, /dev/shm). Exit 1 if a fault
# went undetected, a killed process was not restarted, the landing was lost, or files
# were left behind; timing is printed, never asserted. Detection is read from the
# report's counters summed over every incarnation of a process
# (`counters_all_incarnations`: a killed incarnation's last counters come from its
# crash-surviving page), each from a counter only its fault moves:
#   SIGSTOP estimator  -> estimator imu_gaps (it took IMU samples > 50 ms apart)
#   SIGSTOP controller -> controller loop_stalls (a loop pass > 50 ms after the last)
#   mocap dropout      -> estimator mocap_dropouts (a mocap gap > 50 ms while IMU flowed)
#   flood              -> bridge foreign_source_datagrams (vs the datagrams sent) A restarted controller goes on
# with the hover (it resumes on the mission's clock), so the landing comes when the
# schedule set it: after DURATION_S s.
# Usage: scripts/chaos.sh DURATION_S SEED   (BIN=path/to/incline to skip the build)
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-120}
seed=${2:-1}
if [ -z "${BIN:-}" ]; then
  cargo build --release --quiet --bins
  BIN=target/release/incline
fi
out=$(mktemp -d)
exec python3 - "$BIN" "$duration" "$seed" "$out" <<'PY'
import json, os, random, re, signal, socket, subprocess, sys, time

bin_, duration, seed, out = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
rng = random.Random(seed)
warmup_s = 1.0
# The schedule: one fault every 3..7 s from 5 s on, ending 5 s before the end.
STALL_S = {"estimator": 0.08, "controller": 0.3}
kinds = ["kill9 estimator", "kill9 controller", "kill9 bridge", "stop estimator", "stop controller", "flood", "mocap"]
events, t = [], 5.0
while True:
    t += rng.uniform(3.0, 7.0)
    if t > duration - 5.0:
        break
    events.append((round(t, 2), rng.choice(kinds)))
dropouts = [[t, 0.2] for t, k in events if k == "mocap"]  # [start_s, duration_s]
log = open(f"{out}/up.log", "w", buffering=1)  # line-buffered: a killed soak keeps its log
cmd = [bin_, "up", "--plant", "shm", "--instance", f"chaos{seed}", "--restart", "estimator,controller,bridge",
       "--set", f"controller.hover_before_s={duration}",
       # The bridge listens and locks to the stand-in's source (`--instance` moves the port).
       "--set", "bridge.autopilot_url=\"udpin:127.0.0.1:14580\"",
       "--set", "sim.autopilot_url=\"udpout:127.0.0.1:14580\"",
       "--set", f"sim.sensors.mocap_dropouts_s={json.dumps(dropouts)}",
       "--report", f"{out}/report.json"]
print(f"chaos: {duration:.0f} s, seed {seed}, {len(events)} faults; files in {out}")
up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, bufsize=1)
pids, prefix, lines = {}, None, []
start = None

def read_lines(block_until=None):
    """Reads the launcher's stdout (non-blocking once started)."""
    global prefix, start
    import select
    while True:
        r, _, _ = select.select([up.stdout], [], [], 0.0 if block_until is None else 0.2)
        if not r:
            if block_until is None or block_until():
                return
            continue
        line = up.stdout.readline()
        if not line:
            return
        lines.append(line.rstrip())
        log.write(line)
        m = re.match(r"incline up: run ([^:]+): (.*)", line)
        if m:
            prefix = m.group(1)
            for p in m.group(2).split(", "):
                w = p.split()
                pids[w[0]] = int(w[2])
        m = re.match(r"incline up: restarting (\w+) \(pid (\d+)\)", line)
        if m:
            pids[m.group(1)] = int(m.group(2))
        # The mission's start (a restart's "restarted and started" line is not it).
        if start is None and (" started " in line or line.startswith("incline up: landing started")):
            start = time.monotonic()
        if block_until and block_until():
            return

read_lines(block_until=lambda: start is not None or up.poll() is not None)
if start is None:
    print("chaos: the stack never started"); print("\n".join(lines)); sys.exit(1)

def rss(pid):
    try:
        for l in open(f"/proc/{pid}/status"):
            if l.startswith("VmRSS:"):
                return int(l.split()[1])
    except OSError:
        return None

def bridge_socket():
    """The bridge's UDP port and its peer ('*' unless connected), from ss."""
    pid = pids.get("bridge")
    o = subprocess.run(["ss", "-uanpH"], capture_output=True, text=True).stdout
    for l in o.splitlines():
        if f"pid={pid}," in l:
            w = l.split()
            return int(w[3].rsplit(":", 1)[1]), w[4]
    return None, None

bridge_peers = set()
flood_sent = 0

rss_first, rss_last, injected = {}, {}, []
next_rss = 0.0
garbage = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for at, kind in events:
    while time.monotonic() - start < at and up.poll() is None:
        read_lines()
        now = time.monotonic() - start
        if now >= next_rss:
            next_rss = now + 5.0
            # Keyed by incarnation: a restarted bridge is a new process.
            for n in ("sim", "bridge"):
                key = f"{n} (pid {pids.get(n, 0)})"
                kb = rss(pids.get(n, 0))
                if kb:
                    rss_first.setdefault(key, kb)
                    rss_last[key] = kb
        time.sleep(0.02)
    if up.poll() is not None:
        break
    read_lines()
    what, _, target = kind.partition(" ")
    pid = pids.get(target)
    note = ""
    if what == "kill9":
        os.kill(pid, signal.SIGKILL)
        note = f"pid {pid}"
    elif what == "stop":
        stall = STALL_S[target]
        os.kill(pid, signal.SIGSTOP); time.sleep(stall); os.kill(pid, signal.SIGCONT)
        note = f"pid {pid}, {stall} s"
    elif what == "flood":
        port, peer = bridge_socket()
        if peer and not peer.startswith("*"):
            bridge_peers.add(peer)
        if port:
            # In bursts of 20, 2 ms apart: the bridge's socket buffer is not the test.
            for i in range(200):
                garbage.sendto(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280))), ("127.0.0.1", port))
                flood_sent += 1
                if i % 20 == 19:
                    time.sleep(0.002)
            note = f"200 datagrams to 127.0.0.1:{port}"
        else:
            note = "bridge port not found"
    elif what == "mocap":
        note = "0.2 s dropout (planned in the sim)"
    injected.append((at, kind, note))
read_lines(block_until=lambda: up.poll() is not None)
code = up.wait()
read_lines()
log.close()
try:
    r = json.load(open(f"{out}/report.json"))
except OSError:
    print("chaos: no report; launcher exit", code); print("\n".join(lines[-30:])); sys.exit(1)

fails = r.get("failures", [])
landed_ok = r["ended"] == "finished" and r.get("landed") is True and r.get("abort_reason") is None
restarts = r.get("restarts", {})
counters = r.get("counters", {})
# Summed over every incarnation (a killed one's from its crash-surviving page).
total = r.get("counters_all_incarnations", counters)
dead = r.get("counters_dead_incarnations", {})
def c(proc, key):
    return total.get(proc, {}).get(key, 0)
def incarnations(proc):
    return len(dead.get(proc, [])) + (1 if proc in counters else 0)
rows = []
def row(kind, n, detected, recovered, lost):
    rows.append((kind, n, detected, recovered, lost))
for target in ("estimator", "controller", "bridge"):
    n = sum(1 for _, k, _ in injected if k == f"kill9 {target}")
    if n:
        det = sum(1 for f in fails if f["process"] == target)
        rec = sum(1 for f in fails if f["process"] == target and f.get("recovered_after_ms") is not None)
        worst = max([f.get("recovered_after_ms") or 0 for f in fails if f["process"] == target] or [0])
        row(f"kill -9 {target}", n, min(det, n), min(rec, restarts.get(target, 0), n),
            f"restarted {restarts.get(target, 0)}x, worst back after {worst:.0f} ms")
n = sum(1 for _, k, _ in injected if k == "stop estimator")
if n:
    # Only a stall of the estimator parts its IMU samples by > 50 ms (a restarted one
    # starts afresh; the sim is never stopped).
    gaps = c("estimator", "imu_gaps")
    row(f"SIGSTOP estimator {STALL_S['estimator']} s", n, min(gaps, n), n if landed_ok else 0,
        f"estimator IMU gaps {gaps} over {incarnations('estimator')} incarnation(s);"
        f" controller stale episodes {c('controller', 'stale_episodes')} (estimator kills too),"
        f" rotors stopped on stale {c('controller', 'stopped_on_stale_ticks')} ticks")
n = sum(1 for _, k, _ in injected if k == "stop controller")
if n:
    stalls = c("controller", "loop_stalls")
    row(f"SIGSTOP controller {STALL_S['controller']} s", n, min(stalls, n), n if landed_ok else 0,
        f"controller loop stalls {stalls} over {incarnations('controller')} incarnation(s);"
        f" bridge stale-command events {c('bridge', 'stale_events')} (kills and load too)")
n = sum(1 for _, k, _ in injected if k == "flood")
if n:
    foreign = c("bridge", "foreign_source_datagrams")
    # Each flood counts as detected once the bridge counted its 200 datagrams.
    row("garbage flood", n, min(n, foreign // 200), n if landed_ok else 0,
        f"{flood_sent} datagrams sent, bridge dropped and counted {foreign} from foreign sources"
        f" (malformed {c('bridge', 'foreign_source_malformed')}, other ids {c('bridge', 'foreign_source_other_ids')},"
        f" spoofed {c('bridge', 'foreign_source_spoofed')}) over {incarnations('bridge')} incarnation(s);"
        f" locked peer {r.get('bridge_peer')}, takeovers {c('bridge', 'takeovers')}")
n = sum(1 for _, k, _ in injected if k == "mocap")
if n:
    # A gap in the mocap while the IMU kept flowing (an estimator stall parts both).
    drops = c("estimator", "mocap_dropouts")
    row("mocap dropout 0.2 s", n, min(drops, n), n if landed_ok else 0,
        f"estimator mocap dropouts {drops} (all gaps {c('estimator', 'mocap_gaps')}) over"
        f" {incarnations('estimator')} incarnation(s), frames received {c('estimator', 'mocap_received')}")
print()
print("fault                       injected  detected  recovered  lost / notes")
for kind, n, d, rc, lost in rows:
    print(f"  {kind:<26} {n:>7} {d:>9} {rc:>10}  {lost}")
print(f"run ended: {r['ended']} after {r['sim_time_s']:.1f} s mission time, launcher exit {code}")
td = r.get("touchdown") or {}
print(f"landing after the hover: {'landed' if landed_ok else 'LOST'}"
      + (f", touchdown {td['position_error_m'] * 1e3:.2f} mm, {td['attitude_error_deg']:.3f} deg,"
         f" {td['speed_mps'] * 1e3:.1f} mm/s" if td else "")
      + (f", abort: {r['abort_reason']}" if r.get("abort_reason") else ""))
sim = counters.get("sim", {})
print(f"at the autopilot: longest setpoint gap {sim.get('standin_max_setpoint_gap_us', 0) / 1e3:.1f} ms"
      f" (COM_OF_LOSS_T 1000 ms), failsafes {sim.get('standin_failsafes', 0)},"
      f" arm requests {sim.get('standin_arm_requests', 0)}, OFFBOARD requests {sim.get('standin_offboard_requests', 0)}")
print(f"unexpected failures: {[f for f in fails if f['process'] not in ('estimator', 'controller', 'bridge')]}")
# One line per process name: the first incarnation's first and last sample, and the
# largest growth any incarnation showed (a restarted bridge is a new process).
for name in ("sim", "bridge"):
    keys = [k for k in rss_first if k.startswith(name + " ")]
    if keys:
        k0 = keys[0]
        grow = max(rss_last[k] - rss_first[k] for k in keys)
        print(f"RSS kB {name}: {k0} {rss_first[k0]} -> {rss_last[k0]} ({rss_last[k0] - rss_first[k0]:+d});"
              f" {len(keys)} incarnation(s), largest growth {grow:+d}")
run_dir_left = [p for p in (os.path.join(os.environ.get("XDG_RUNTIME_DIR", ""), "incline", "runs", prefix),
                            f"/tmp/incline-{os.geteuid()}/runs/{prefix}") if os.path.exists(p)]
shm_left = [f for f in os.listdir("/dev/shm") if f.startswith(prefix + "_")]
print(f"files left: run dir {run_dir_left or 'none'}, /dev/shm {shm_left or 'none'}, report {r.get('leftover_files') or 'none'}")
bad = [k for k, n, d, rc, _ in rows if d < n] + [k for k, n, d, rc, _ in rows if k.startswith("kill") and rc < n]
if not landed_ok:
    bad.append("landing lost")
if sim.get("standin_failsafes", 0):
    bad.append("autopilot failsafe")
if run_dir_left or shm_left or r.get("leftover_files"):
    bad.append("files left behind")
if bad:
    print(f"chaos: FAILED: {bad}")
    sys.exit(1)
print("chaos: every fault detected, every killed process restarted, landed, nothing left behind")
PY
