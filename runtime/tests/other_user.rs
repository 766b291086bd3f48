//! Shared memory works for every user of the machine, in any order: root, then an
//! ordinary user (`incline-test`, created if missing), then root again, each with
//! its own private iceoryx2 root, while iceoryx2's shared default `/tmp/iceoryx2`
//! exists and belongs to root (mode 750, the state that used to lock others out).
//! A per-user directory that another user planted as a symbolic link is refused.
//! Needs root (to create the user and `su` to it): skipped, saying so, otherwise.

mod common;

use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use incline_runtime::ipc::{self, leftover_files, leftover_files_in, Context};
use incline_runtime::msg::{topics, MotorCommand};
use incline_runtime::private_dir::{self, RunDir};

const USER: &str = "incline-test";
const ROLE: &str = "INCLINE_OTHER_USER_ROLE";
const ENTRY: &str = "child_entry_point";
const WAIT: Duration = Duration::from_secs(5);

/// One publish → receive round trip on the default (per-user) root and one on a
/// fresh run directory's root; returns a description on failure.
fn round_trips(tag: &str) -> Result<(), String> {
    let prefix = ipc::unique_prefix(tag);
    {
        let ctx = Context::new(&prefix).map_err(|e| format!("context: {e}"))?;
        let mut p = ctx
            .publisher_for(topics::MOTOR_COMMAND)
            .map_err(|e| e.to_string())?;
        let mut s = ctx
            .subscriber_for(topics::MOTOR_COMMAND, Duration::MAX)
            .map_err(|e| e.to_string())?;
        let mut m = MotorCommand::default();
        m.rotor_speed_radps[0] = 7.0;
        p.publish(m).map_err(|e| e.to_string())?;
        if s.wait(WAIT).map_err(|e| e.to_string())? != 1 {
            return Err("no sample on the default root".into());
        }
    }
    let left = leftover_files(&prefix).map_err(|e| e.to_string())?;
    if !left.is_empty() {
        return Err(format!("leftovers: {left:?}"));
    }
    let run = RunDir::create(tag).map_err(|e| format!("run dir: {e}"))?;
    let root = run.iox_root().map_err(|e| e.to_string())?;
    {
        // The run's own root isolates it: a short prefix keeps the socket paths short.
        let ctx = Context::with_root(&root, "r", "run").map_err(|e| e.to_string())?;
        let mut p = ctx.publisher_for(topics::IMU).map_err(|e| e.to_string())?;
        let mut s = ctx
            .subscriber_for(topics::IMU, Duration::MAX)
            .map_err(|e| e.to_string())?;
        p.publish(Default::default()).map_err(|e| e.to_string())?;
        if s.wait(WAIT).map_err(|e| e.to_string())? != 1 {
            return Err("no sample on the run's root".into());
        }
    }
    let left = leftover_files_in(&root, "r").map_err(|e| e.to_string())?;
    if !left.is_empty() {
        return Err(format!("run leftovers: {left:?}"));
    }
    let path = run.path().to_path_buf();
    drop(run);
    if path.exists() {
        return Err(format!("{} not removed on drop", path.display()));
    }
    Ok(())
}

/// The child side, run as the other user; without the role it does nothing.
#[test]
fn child_entry_point() {
    let Ok(role) = std::env::var(ROLE) else {
        return;
    };
    let _watchdog = common::watchdog("other-user child", 60);
    match role.as_str() {
        "roundtrip" => match round_trips("ouser") {
            Ok(()) => println!("CHILD-OK"),
            Err(e) => println!("CHILD-FAIL {e}"),
        },
        "rt" => {
            let rt = incline_runtime::rt::RtConfig::realtime(80, Some(0)).apply();
            println!(
                "CHILD-RT {}",
                serde_json::to_string(rt.applied()).expect("json")
            );
        }
        "planted" => match private_dir::user_dir() {
            Ok(d) => println!("CHILD-ACCEPTED {}", d.display()),
            Err(e) => println!("CHILD-REFUSED {e}"),
        },
        other => panic!("unknown role {other}"),
    }
}

fn run_as_user(role: &str) -> String {
    let exe = std::env::current_exe().unwrap();
    let cmd = format!(
        "{ROLE}={role} {} --exact {ENTRY} --nocapture --test-threads=1 -q",
        exe.display()
    );
    let out = Command::new("su")
        .args([USER, "-s", "/bin/sh", "-c", &cmd])
        .env_remove(ipc::ROOT_ENV)
        .output()
        .expect("run su");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    eprintln!(
        "as {USER} ({role}): {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

fn user_uid() -> Option<u32> {
    let out = Command::new("id").args(["-u", USER]).output().ok()?;
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

#[test]
fn root_then_an_ordinary_user_then_root_each_get_working_shared_memory() {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("SKIPPED: needs root to create {USER} and su to it");
        return;
    }
    let _watchdog = common::watchdog("other_user", 120);
    if user_uid().is_none() {
        let st = Command::new("useradd")
            .args(["-m", USER])
            .status()
            .expect("useradd");
        assert!(st.success(), "useradd {USER} failed");
    }
    let uid = user_uid().expect("uid of the test user");
    // The state that used to lock every other user out: iceoryx2's shared default
    // root owned by root, mode 750.
    let shared = Path::new(ipc::IOX_ROOT_DIR);
    if !shared.exists() {
        std::fs::DirBuilder::new()
            .mode(0o750)
            .create(shared)
            .unwrap();
    }
    round_trips("oroot").expect("root before the user");
    let out = run_as_user("roundtrip");
    assert!(out.contains("CHILD-OK"), "ordinary user after root: {out}");
    round_trips("oroot").expect("root after the user");

    // An ordinary user asking for FIFO 80 gets the normal scheduler, and the
    // applied setting says so (it used to repeat the request).
    let out = run_as_user("rt");
    let json = out
        .lines()
        .find_map(|l| l.strip_prefix("CHILD-RT "))
        .unwrap_or_else(|| panic!("no rt line: {out}"));
    let applied: serde_json::Value = serde_json::from_str(json).unwrap();
    assert_eq!(
        applied["fifo_priority"],
        serde_json::Value::Null,
        "{applied}"
    );
    assert_eq!(applied["policy"], "SCHED_OTHER", "{applied}");
    assert!(
        !applied["warnings"].as_array().unwrap().is_empty(),
        "{applied}"
    );

    // A per-user directory planted by someone else (here root, as a link to a
    // directory it owns) is refused, not followed.
    let user_dir = std::path::PathBuf::from(format!("/tmp/incline-{uid}"));
    let aside =
        std::path::PathBuf::from(format!("/tmp/incline-{uid}.aside-{}", std::process::id()));
    let had = std::fs::symlink_metadata(&user_dir).is_ok();
    if had {
        std::fs::rename(&user_dir, &aside).unwrap();
    }
    let bait = std::env::temp_dir().join(format!("incline-bait-{}", std::process::id()));
    std::fs::create_dir_all(&bait).unwrap();
    std::fs::set_permissions(&bait, std::fs::Permissions::from_mode(0o777)).unwrap();
    std::os::unix::fs::symlink(&bait, &user_dir).unwrap();
    let out = run_as_user("planted");
    std::fs::remove_file(&user_dir).unwrap();
    let _ = std::fs::remove_dir_all(&bait);
    if had {
        std::fs::rename(&aside, &user_dir).unwrap();
    }
    assert!(out.contains("CHILD-REFUSED"), "planted link: {out}");
    assert!(out.contains("symbolic link"), "names the reason: {out}");
}
