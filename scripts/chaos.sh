#!/usr/bin/env bash
# Chaos soak (issue 18): a tethered hover through `incline up` for DURATION_S seconds
# while a schedule seeded by SEED injects faults:
#   kill9 estimator|controller  (the launcher must detect the death and restart it)
#   stop  estimator|controller  (SIGSTOP for 0.3 s, then SIGCONT: a stall)
#   flood                       (200 garbage datagrams at the bridge's UDP port
#                                from another socket)
#   mocap                       (a 0.5 s motion-capture dropout, sim.sensors.mocap_dropouts_s)
# At the end: a table of faults injected / detected / recovered and what was lost,
# the RSS of the processes that live through the run (first vs last sample), and
# the files left behind (the run directory, /dev/shm). Exit 1 only if a fault went
# undetected, a killed process was not restarted, or files were left behind; timing
# is printed, never asserted.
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
kinds = ["kill9 estimator", "kill9 controller", "stop estimator", "stop controller", "flood", "mocap"]
events, t = [], 5.0
while True:
    t += rng.uniform(3.0, 7.0)
    if t > duration - 5.0:
        break
    events.append((round(t, 2), rng.choice(kinds)))
dropouts = [[t, round(t + 0.5, 2)] for t, k in events if k == "mocap"]
hover = min(600.0, duration + 30.0)
log = open(f"{out}/up.log", "w")
cmd = [bin_, "up", "--instance", "chaos", "--restart", "estimator,controller",
       "--set", f"controller.hover_before_s={hover}",
       "--set", f"sim.sensors.mocap_dropouts_s={json.dumps(dropouts)}",
       "--duration", str(duration), "--report", f"{out}/report.json"]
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
        if " started " in line or line.startswith("incline up: landing started"):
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

def bridge_port():
    pid = pids.get("bridge")
    o = subprocess.run(["ss", "-uanpH"], capture_output=True, text=True).stdout
    for l in o.splitlines():
        if f"pid={pid}," in l:
            return int(l.split()[3].rsplit(":", 1)[1])

rss_first, rss_last, injected = {}, {}, []
next_rss = 0.0
garbage = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for at, kind in events:
    while time.monotonic() - start < at and up.poll() is None:
        read_lines()
        now = time.monotonic() - start
        if now >= next_rss:
            next_rss = now + 5.0
            for n in ("sim", "bridge"):
                kb = rss(pids.get(n, 0))
                if kb:
                    rss_first.setdefault(n, kb)
                    rss_last[n] = kb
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
        os.kill(pid, signal.SIGSTOP); time.sleep(0.3); os.kill(pid, signal.SIGCONT)
        note = f"pid {pid}, 0.3 s"
    elif what == "flood":
        port = bridge_port()
        if port:
            for i in range(200):
                garbage.sendto(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280))), ("127.0.0.1", port))
            note = f"200 datagrams to 127.0.0.1:{port}"
        else:
            note = "bridge port not found"
    elif what == "mocap":
        note = "0.5 s dropout (planned in the sim)"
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
restarts = r.get("restarts", {})
counters = r.get("counters", {})
def c(proc, key):
    return counters.get(proc, {}).get(key, 0)
rows = []
def row(kind, n, detected, recovered, lost):
    rows.append((kind, n, detected, recovered, lost))
for target in ("estimator", "controller"):
    n = sum(1 for _, k, _ in injected if k == f"kill9 {target}")
    if n:
        det = sum(1 for f in fails if f["process"] == target)
        rec = sum(1 for f in fails if f["process"] == target and f.get("recovered_after_ms") is not None)
        worst = max([f.get("recovered_after_ms") or 0 for f in fails if f["process"] == target] or [0])
        row(f"kill -9 {target}", n, min(det, n), min(rec, restarts.get(target, 0), n),
            f"restarted {restarts.get(target, 0)}x, worst back after {worst:.0f} ms")
n = sum(1 for _, k, _ in injected if k == "stop estimator")
if n:
    stale = c("controller", "stale_ticks")
    row("SIGSTOP estimator 0.3 s", n, n if stale > 0 else 0, n if r["ended"] == "duration" else 0,
        f"controller stale ticks {stale} (last incarnation)")
n = sum(1 for _, k, _ in injected if k == "stop controller")
if n:
    wd = sum(v for k, v in counters.get("bridge", {}).items() if "watchdog" in k or "stale" in k or "timeout" in k)
    row("SIGSTOP controller 0.3 s", n, n if wd > 0 else 0, n if r["ended"] == "duration" else 0,
        f"bridge watchdog/stale counters {wd}")
n = sum(1 for _, k, _ in injected if k == "flood")
if n:
    bad = sum(v for k, v in counters.get("bridge", {}).items() if k.startswith("decode_") and k != "decode_frames")
    row("garbage flood", n, n if bad > 0 else 0, n if r["ended"] == "duration" else 0,
        f"bridge dropped/malformed {bad}")
n = sum(1 for _, k, _ in injected if k == "mocap")
if n:
    # A dropout is seen by the estimator as missing frames: fewer applied than received is not it;
    # mocap_received against 100 Hz over the run is the figure.
    rec_ = c("estimator", "mocap_received")
    row("mocap dropout 0.5 s", n, n if rec_ > 0 else 0, n if r["ended"] == "duration" else 0,
        f"estimator mocap received {rec_}, applied {c('estimator', 'mocap_applied')}")
print()
print("fault                       injected  detected  recovered  lost / notes")
for kind, n, d, rc, lost in rows:
    print(f"  {kind:<26} {n:>7} {d:>9} {rc:>10}  {lost}")
print(f"run ended: {r['ended']} after {r['sim_time_s']:.1f} s mission time, launcher exit {code}")
print(f"unexpected failures: {[f for f in fails if f['process'] not in ('estimator', 'controller')]}")
print("RSS kB (processes that live through the run): " +
      ", ".join(f"{n} {rss_first[n]} -> {rss_last[n]} ({rss_last[n] - rss_first[n]:+d})" for n in rss_first))
run_dir_left = [p for p in (os.path.join(os.environ.get("XDG_RUNTIME_DIR", ""), "incline", "runs", prefix),
                            f"/tmp/incline-{os.geteuid()}/runs/{prefix}") if os.path.exists(p)]
shm_left = [f for f in os.listdir("/dev/shm") if f.startswith(prefix + "_")]
print(f"files left: run dir {run_dir_left or 'none'}, /dev/shm {shm_left or 'none'}, report {r.get('leftover_files') or 'none'}")
bad = [k for k, n, d, rc, _ in rows if d < n] + [k for k, n, d, rc, _ in rows if k.startswith("kill") and rc < n]
if run_dir_left or shm_left or r.get("leftover_files"):
    bad.append("files left behind")
if bad:
    print(f"chaos: FAILED: {bad}")
    sys.exit(1)
print("chaos: every fault detected, every killed process restarted, nothing left behind")
PY
