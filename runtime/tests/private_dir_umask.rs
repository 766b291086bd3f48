//! Private directories come out 0700 whatever the process's umask is at the moment
//! they are created. iceoryx2 0.10 narrows the umask (process-wide) while it binds an
//! event socket, so another thread's directory created in that moment got 0600 and
//! was then refused ("mode 600, expected 700"): seen in runtime/tests/ipc_processes.rs
//! under the suite's load. Its own test binary: the umask is the whole process's.

use std::os::unix::fs::PermissionsExt;

use incline_runtime::private_dir::{ensure_private_dir, RunDir};

fn mode(p: &std::path::Path) -> u32 {
    std::fs::symlink_metadata(p).unwrap().permissions().mode() & 0o777
}

#[test]
fn a_private_dir_created_under_a_narrow_umask_is_0700_and_accepted() {
    let base = std::env::temp_dir().join(format!("incline-umask-{}", std::process::id()));
    // iceoryx2's umask for an owner-read-write socket: !0600 = 0177.
    // SAFETY: umask has no preconditions; this binary has one test, no other thread.
    let old = unsafe { libc::umask(0o177) };
    let made = ensure_private_dir(&base);
    let run = made
        .as_ref()
        .ok()
        .map(|_| RunDir::create_in(&base, "umask"));
    // SAFETY: as above; the old mask back.
    unsafe { libc::umask(old) };
    made.unwrap();
    assert_eq!(mode(&base), 0o700);
    let run = run.unwrap().unwrap();
    assert_eq!(mode(run.path()), 0o700);
    // What exists is still only checked, never changed: a 0755 directory is refused.
    let wide = base.join("wide");
    std::fs::create_dir(&wide).unwrap();
    std::fs::set_permissions(&wide, std::fs::Permissions::from_mode(0o755)).unwrap();
    let err = ensure_private_dir(&wide).unwrap_err();
    assert!(err.to_string().contains("mode 755, expected 700"), "{err}");
    assert_eq!(mode(&wide), 0o755);
    drop(run);
    std::fs::remove_dir_all(&base).unwrap();
}
