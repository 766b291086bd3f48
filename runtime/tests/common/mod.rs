//! Helpers shared by the IPC tests: a watchdog against hangs (never a timing
//! assertion), a unique prefix per test, and child processes that are killed when
//! the test ends.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::Duration;

/// Env var that selects the child role when the test binary re-runs itself.
pub const ROLE_VAR: &str = "INCLINE_IPC_TEST_ROLE";
pub const PREFIX_VAR: &str = "INCLINE_IPC_TEST_PREFIX";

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

pub fn test_prefix(test: &str) -> String {
    incline_runtime::ipc::unique_prefix(&format!("itest-{test}"))
}

/// A child process that is SIGKILLed and reaped when dropped.
pub struct ChildGuard {
    pub child: Child,
    pub stdout: BufReader<ChildStdout>,
}

impl ChildGuard {
    /// Re-runs this test binary with only `entry_test` selected and the role in the
    /// environment.
    pub fn spawn(entry_test: &str, role: &str, prefix: &str) -> ChildGuard {
        let exe = std::env::current_exe().expect("test binary path");
        let mut child = Command::new(exe)
            .args([
                "--exact",
                entry_test,
                "--nocapture",
                "--test-threads=1",
                "-q",
            ])
            .env(ROLE_VAR, role)
            .env(PREFIX_VAR, prefix)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn child test process");
        let stdout = BufReader::new(child.stdout.take().expect("child stdout"));
        ChildGuard { child, stdout }
    }

    /// Reads the child's stdout until a line equal to `marker`; false at EOF.
    pub fn wait_for_line(&mut self, marker: &str) -> bool {
        let mut line = String::new();
        loop {
            line.clear();
            match self.stdout.read_line(&mut line) {
                Ok(0) | Err(_) => return false,
                Ok(_) if line.trim() == marker => return true,
                Ok(_) => {}
            }
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
