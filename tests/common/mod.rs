//! The launcher harness shared by the tests that run `incline up` as a user does
//! (tests/up.rs, tests/faults.rs): start it, read its output line by line, find the
//! run's prefix and process ids, signal processes, check that nothing is left.
// Each test binary uses its own part of it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use incline_runtime::ipc::{leftover_files, unique_prefix};

/// Aborts the test binary if the guard it returns lives longer than `secs` (a
/// hung child process must not hang CI). Dropping the guard disarms it, so a
/// finished test's watchdog never fires while later tests of the binary run.
#[must_use = "the watchdog is disarmed when this guard is dropped"]
pub fn watchdog(name: &'static str, secs: u64) -> Watchdog {
    let (disarm, armed) = std::sync::mpsc::channel::<()>();
    std::thread::spawn(move || {
        if let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
            armed.recv_timeout(Duration::from_secs(secs))
        {
            eprintln!("watchdog: {name} still running after {secs} s, aborting");
            std::process::abort();
        }
    });
    Watchdog { _disarm: disarm }
}

/// Disarms its [`watchdog`] when dropped.
pub struct Watchdog {
    _disarm: std::sync::mpsc::Sender<()>,
}

/// A fresh report path in the temp directory.
pub fn report_path(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!("{}.json", unique_prefix(tag)))
}

/// `incline up ARGS` whose stdout is read line by line; killed when dropped. The
/// restart policy is the default one (the environment's is removed).
pub struct Launcher {
    child: Child,
    out: BufReader<std::process::ChildStdout>,
    /// The launcher's stdin (the operator's lines) when started with
    /// [`Launcher::start_with_stdin`].
    stdin: Option<std::process::ChildStdin>,
    pub seen: Vec<String>,
}

impl Launcher {
    pub fn start(args: &[&str]) -> Launcher {
        Self::spawn(args, Stdio::inherit())
    }

    /// As [`Launcher::start`], with a pipe to the launcher's stdin ([`Launcher::type_line`]).
    pub fn start_with_stdin(args: &[&str]) -> Launcher {
        Self::spawn(args, Stdio::piped())
    }

    fn spawn(args: &[&str], stdin: Stdio) -> Launcher {
        // Free ports for every run (`--instance`), so that test binaries running at
        // once, or another incline up on the machine, never collide on a port.
        let instance = unique_prefix("t");
        let own: &[&str] = if args.contains(&"--instance") {
            &[]
        } else {
            &["--instance", &instance]
        };
        // These tests measure the shared-memory plant's stack (its sim, truth and
        // topics); the wire plant, `up`'s default, has tests/up_wire.rs.
        let plant: &[&str] = if args.contains(&"--plant") {
            &[]
        } else {
            &["--plant", "shm"]
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_incline"))
            .arg("up")
            .args(args)
            .args(own)
            .args(plant)
            // The launcher's timer baseline (2 s by default) in 0.5 s, as
            // tests/record.rs and tests/live.rs run it: no test asserts more of it
            // than that it has samples and how it ran.
            .env("INCLINE_UP_BASELINE_S", "0.5")
            .env_remove("INCLINE_UP_RESTART")
            .stdin(stdin)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start incline up");
        let out = BufReader::new(child.stdout.take().unwrap());
        Launcher {
            stdin: child.stdin.take(),
            child,
            out,
            seen: Vec::new(),
        }
    }

    /// Types `line` on the launcher's stdin as an operator would.
    pub fn type_line(&mut self, line: &str) {
        use std::io::Write;
        let s = self.stdin.as_mut().expect("started with start_with_stdin");
        writeln!(s, "{line}")
            .and_then(|_| s.flush())
            .expect("write stdin");
    }

    /// Reads until a line containing `needle`; false at the end of the output.
    pub fn wait_for(&mut self, needle: &str) -> bool {
        let mut line = String::new();
        loop {
            line.clear();
            match self.out.read_line(&mut line) {
                Ok(0) | Err(_) => return false,
                Ok(_) => {
                    print!("{line}");
                    self.seen.push(line.trim_end().to_string());
                    if line.contains(needle) {
                        return true;
                    }
                }
            }
        }
    }

    /// The run prefix and the process ids from the launcher's first line.
    pub fn run_info(&self) -> (String, Vec<(String, u32)>) {
        let line = self
            .seen
            .iter()
            .find(|l| l.starts_with("incline up: run "))
            .expect("run line");
        let rest = line.trim_start_matches("incline up: run ");
        let (prefix, procs) = rest.split_once(": ").unwrap();
        let pids = procs
            .split(", ")
            .map(|p| {
                let w: Vec<&str> = p.split_whitespace().collect();
                (w[0].to_string(), w[2].parse().unwrap())
            })
            .collect();
        (prefix.to_string(), pids)
    }

    /// Pids of restarted processes ("incline up: restarting NAME (pid N)").
    pub fn restarted_pids(&self) -> Vec<(String, u32)> {
        self.seen
            .iter()
            .filter_map(|l| l.strip_prefix("incline up: restarting "))
            .filter_map(|r| {
                let (name, rest) = r.split_once(" (pid ")?;
                Some((name.to_string(), rest.trim_end_matches(')').parse().ok()?))
            })
            .collect()
    }

    /// Reads the rest of the output; the launcher's exit code.
    pub fn finish(&mut self) -> i32 {
        while self.wait_for("\u{0}") {}
        self.child.wait().unwrap().code().unwrap_or(-1)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for Launcher {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `kill SIG PID`.
pub fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} {pid}");
}

/// What [`fault_during_landing`] does to its victim.
pub enum Fault {
    /// `kill -KILL`.
    Kill,
    /// `kill -STOP`, then `kill -CONT` after this long.
    Stop(std::time::Duration),
}

/// An `incline up` landing (`--plant shm`, the launcher's default here) with `fault`
/// done to the process `victim` 0.5 s into its land phase; runs it to its end.
/// Returns the finished launcher, its exit code, the run's prefix and its first
/// incarnations' pids, and the report path.
pub fn fault_during_landing(
    tag: &str,
    victim: &str,
    fault: Fault,
) -> (Launcher, i32, String, Vec<(String, u32)>, PathBuf) {
    fault_during_landing_with(tag, victim, fault, &[])
}

/// As [`fault_during_landing`], with `extra` arguments to `incline up`.
pub fn fault_during_landing_with(
    tag: &str,
    victim: &str,
    fault: Fault,
    extra: &[&str],
) -> (Launcher, i32, String, Vec<(String, u32)>, PathBuf) {
    let report = report_path(tag);
    let mut args = vec![
        "--scenario",
        "landing",
        "--report",
        report.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let mut up = Launcher::start(&args);
    assert!(up.wait_for("phase land"), "the landing never began");
    let (prefix, pids) = up.run_info();
    std::thread::sleep(std::time::Duration::from_millis(500));
    let (_, pid) = pids
        .iter()
        .find(|(n, _)| n == victim)
        .unwrap_or_else(|| panic!("no process {victim} in {pids:?}"));
    match fault {
        Fault::Kill => signal(*pid, "-KILL"),
        Fault::Stop(d) => {
            signal(*pid, "-STOP");
            std::thread::sleep(d);
            signal(*pid, "-CONT");
        }
    }
    let code = up.finish();
    (up, code, prefix, pids, report)
}

/// True while `pid` exists and is not a zombie.
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => !s
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
        Err(_) => false,
    }
}

/// No process of the run outlived the launcher and no iceoryx2 file is left.
pub fn assert_clean(prefix: &str, pids: &[(String, u32)]) {
    for (name, pid) in pids {
        // The launcher reaps its children before it exits.
        assert!(!alive(*pid), "{name} (pid {pid}) outlived the launcher");
    }
    let left = leftover_files(prefix).unwrap();
    assert!(left.is_empty(), "leftover iceoryx2 files: {left:?}");
    // The run's private directory (its iceoryx2 root inside) is removed too.
    let dir = incline_runtime::private_dir::runs_dir()
        .unwrap()
        .join(prefix);
    assert!(!dir.exists(), "the run directory {} is left", dir.display());
}

/// The JSON report at `p` (removed after reading).
pub fn read_json(p: &Path) -> serde_json::Value {
    let r =
        serde_json::from_str(&std::fs::read_to_string(p).expect("report written")).expect("JSON");
    let _ = std::fs::remove_file(p);
    r
}

/// The number `v[k]` of a report (panics naming the key when it is missing).
pub fn number(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64()
        .unwrap_or_else(|| panic!("{k} missing in {v}"))
}

/// The counter `counters.PROCESS.K` of a report.
pub fn counter(r: &serde_json::Value, process: &str, k: &str) -> u64 {
    r["counters"][process][k]
        .as_u64()
        .unwrap_or_else(|| panic!("counter {process}.{k} in {}", r["counters"][process]))
}

/// The names of a report's phases, in order.
pub fn phase_names(r: &serde_json::Value) -> Vec<String> {
    r["phases"]
        .as_array()
        .expect("phases")
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect()
}

/// The bridge's sequence events of a report (`bridge_events[].event`).
pub fn bridge_events(r: &serde_json::Value) -> Vec<String> {
    r["bridge_events"]
        .as_array()
        .expect("bridge_events")
        .iter()
        .map(|e| e["event"].as_str().unwrap().to_string())
        .collect()
}

/// The operator log of a report: (input, outcome) per line.
pub fn operator_log(r: &serde_json::Value) -> Vec<(String, String)> {
    r["operator"]
        .as_array()
        .expect("operator")
        .iter()
        .map(|e| {
            (
                e["input"].as_str().unwrap().to_string(),
                e["outcome"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

/// A touchdown (`touchdown` of a report or of the emulator's outcome) within
/// issue 2's bounds: 1 cm, 1°, 5 cm/s.
pub fn assert_touchdown_within_issue_2_bounds(td: &serde_json::Value) {
    assert!(number(td, "position_error_m") < 0.01, "{td}");
    assert!(number(td, "attitude_error_deg") < 1.0, "{td}");
    assert!(number(td, "speed_mps") < 0.05, "{td}");
}

/// A binary's tests run on parallel threads. One whose assertions read real-time
/// stream rates (an `incline up` recording) holds [`cpu_alone`]; the CPU-bound ones
/// beside it (in-process `incline sim` runs) hold [`cpu_shared`], so they never
/// overlap: a saturated 2-vCPU VM is descheduled by its host for milliseconds, and
/// the stalls it gives the real-time processes are the machine's, not the code's.
pub fn cpu_alone() -> std::sync::RwLockWriteGuard<'static, ()> {
    CPU.write().unwrap_or_else(|e| e.into_inner())
}

pub fn cpu_shared() -> std::sync::RwLockReadGuard<'static, ()> {
    CPU.read().unwrap_or_else(|e| e.into_inner())
}

static CPU: std::sync::RwLock<()> = std::sync::RwLock::new(());
