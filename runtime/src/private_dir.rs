//! Per-user, per-run private state (a leaf: imports nothing of the crate).
//!
//! - [`user_dir`]: `$XDG_RUNTIME_DIR/incline` when that is a private directory of ours,
//!   else `/tmp/incline-<uid>`; created 0700, refused when it is a symlink, not a
//!   directory, not ours or not 0700 (nothing planted by another user is followed).
//! - [`RunDir`]: `user_dir()/runs/<tag>-<pid>-<n>`, 0700, removed on drop;
//!   [`dead_runs`] lists the run directories whose process is gone (for the sweep
//!   at the next start, see `ipc::sweep_dead_runs`).
//! - [`ensure_private_dir`]: the check behind both, for any path.

use std::io;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// Subdirectory of a run directory that is its iceoryx2 root.
pub const IOX_SUBDIR: &str = "i";

/// Subdirectory of [`user_dir`] that holds the run directories.
pub const RUNS_SUBDIR: &str = "runs";

fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

fn refuse(path: &Path, why: &str) -> io::Error {
    io::Error::new(
        io::ErrorKind::PermissionDenied,
        format!("refusing {}: {why}", path.display()),
    )
}

/// Checks an existing directory entry without following it: a real directory, owned
/// by the effective user, mode exactly 0700.
fn check_private(path: &Path) -> io::Result<()> {
    let meta = std::fs::symlink_metadata(path)?;
    if meta.file_type().is_symlink() {
        return Err(refuse(path, "it is a symbolic link"));
    }
    if !meta.is_dir() {
        return Err(refuse(path, "it is not a directory"));
    }
    if meta.uid() != euid() {
        return Err(refuse(
            path,
            &format!("owned by uid {}, not by us (uid {})", meta.uid(), euid()),
        ));
    }
    if meta.mode() & 0o777 != 0o700 {
        return Err(refuse(
            path,
            &format!("mode {:o}, expected 700", meta.mode() & 0o777),
        ));
    }
    // Open it without following links and compare with what lstat saw, so a swap
    // between the two calls is noticed.
    let dir = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_DIRECTORY)
        .open(path)?;
    let opened = dir.metadata()?;
    if opened.dev() != meta.dev() || opened.ino() != meta.ino() {
        return Err(refuse(path, "it changed while being checked"));
    }
    Ok(())
}

/// Creates the directory `path` (an existing entry is an error) and makes its mode
/// exactly 0700, then checks it as [`check_private`] does.
///
/// The mode is set again through the opened directory because the umask is the
/// whole process's: iceoryx2 0.10 narrows it for a moment while it binds an event
/// socket (`umask(!permission)`, e.g. 0177), so a directory created on another
/// thread in that moment comes out 0600. Only what this call created is changed.
fn create_private(path: &Path) -> io::Result<()> {
    std::fs::DirBuilder::new().mode(0o700).create(path)?;
    let dir = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_DIRECTORY)
        .open(path)?;
    dir.set_permissions(std::os::unix::fs::PermissionsExt::from_mode(0o700))?;
    check_private(path)
}

/// Creates `path` with mode 0700 (its parent must exist), or accepts it when it
/// already exists as a private directory of ours (see the module docs). Never
/// changes the mode or owner of something that exists.
pub fn ensure_private_dir(path: &Path) -> io::Result<()> {
    match create_private(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => check_private(path),
        // A refusal of what was just created already names the path.
        Err(e) if e.kind() == io::ErrorKind::PermissionDenied => Err(e),
        Err(e) => Err(io::Error::new(
            e.kind(),
            format!("creating {}: {e}", path.display()),
        )),
    }
}

/// The per-user base directory of incline's private state (created if missing).
pub fn user_dir() -> io::Result<PathBuf> {
    if let Some(xdg) = std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
        // Only a runtime directory that is really ours and private (as the XDG spec
        // requires) is used; anything else falls back to /tmp.
        if xdg.is_absolute() && check_private(&xdg).is_ok() {
            let dir = xdg.join("incline");
            ensure_private_dir(&dir)?;
            return Ok(dir);
        }
    }
    let dir = PathBuf::from(format!("/tmp/incline-{}", euid()));
    ensure_private_dir(&dir)?;
    Ok(dir)
}

/// Where [`RunDir::create`] puts run directories: `user_dir()/runs` (created).
pub fn runs_dir() -> io::Result<PathBuf> {
    let dir = user_dir()?.join(RUNS_SUBDIR);
    ensure_private_dir(&dir)?;
    Ok(dir)
}

/// A private directory for one run, removed (with its content) when dropped.
#[derive(Debug)]
pub struct RunDir {
    path: PathBuf,
    keep: bool,
}

impl RunDir {
    /// `runs_dir()/<tag>-<pid>-<n>` (n < 100000), mode 0700. `tag` must be non-empty ASCII
    /// letters, digits, `_` or `.` (no `-`: it separates the pid).
    pub fn create(tag: &str) -> io::Result<RunDir> {
        Self::create_in(&runs_dir()?, tag)
    }

    /// [`RunDir::create`] under another private base directory.
    pub fn create_in(base: &Path, tag: &str) -> io::Result<RunDir> {
        if tag.is_empty()
            || !tag
                .bytes()
                .all(|c| c.is_ascii_alphanumeric() || c == b'_' || c == b'.')
        {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("run tag {tag:?}: only ASCII letters, digits, '_' and '.'"),
            ));
        }
        check_private(base)?;
        // Short names: iceoryx2's event sockets live under the run and a unix socket
        // path has at most 107 bytes (see `ipc::MAX_ROOT_AND_FILE_PREFIX`).
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let path = base.join(format!("{tag}-{}-{}", std::process::id(), nanos % 100_000));
        // A plain create: an existing entry (whatever it is) is an error, not reused.
        create_private(&path).map_err(|e| {
            if e.kind() == io::ErrorKind::PermissionDenied {
                e
            } else {
                io::Error::new(e.kind(), format!("creating {}: {e}", path.display()))
            }
        })?;
        Ok(RunDir { path, keep: false })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The iceoryx2 root of this run (`<run>/i`, created private): pass it to
    /// `ipc::Context::with_root` in every process of the run (or set
    /// `ipc::ROOT_ENV` to it for them), with a short service prefix.
    pub fn iox_root(&self) -> io::Result<PathBuf> {
        let p = self.path.join(IOX_SUBDIR);
        ensure_private_dir(&p)?;
        Ok(p)
    }

    /// Leaves the directory on disk (e.g. for a post-mortem); returns its path.
    pub fn keep(mut self) -> PathBuf {
        self.keep = true;
        self.path.clone()
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        if !self.keep {
            let _ = remove_run_dir(&self.path);
        }
    }
}

/// Removes a run directory after checking it is a private directory of ours
/// (`remove_dir_all` does not follow symbolic links inside it).
pub fn remove_run_dir(path: &Path) -> io::Result<()> {
    check_private(path)?;
    std::fs::remove_dir_all(path)
}

/// The pid in a run directory name `<tag>-<pid>-<nanos>` made with `tag`.
pub fn run_dir_pid(name: &str, tag: &str) -> Option<u32> {
    let rest = name.strip_prefix(tag)?.strip_prefix('-')?;
    let (pid, nanos) = rest.split_once('-')?;
    nanos.parse::<u32>().ok()?;
    pid.parse().ok()
}

/// True while a process with this pid exists (kill(pid, 0); EPERM counts as alive).
pub fn pid_alive(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    if pid <= 0 {
        return false;
    }
    // SAFETY: signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid, 0) };
    rc == 0 || io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Run directories of `tag` under `base` whose creating process is gone.
pub fn dead_runs_in(base: &Path, tag: &str) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(base) else {
        return Vec::new();
    };
    let mut dead: Vec<PathBuf> = entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name();
            let pid = run_dir_pid(name.to_str()?, tag)?;
            (!pid_alive(pid)).then(|| e.path())
        })
        .collect();
    dead.sort();
    dead
}

/// [`dead_runs_in`] of [`runs_dir`].
pub fn dead_runs(tag: &str) -> io::Result<Vec<PathBuf>> {
    Ok(dead_runs_in(&runs_dir()?, tag))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn scratch(name: &str) -> PathBuf {
        let base =
            std::env::temp_dir().join(format!("incline-pdtest-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let _ = std::fs::remove_file(&base);
        base
    }

    #[test]
    fn creates_0700_and_accepts_it_again() {
        let d = scratch("ok");
        ensure_private_dir(&d).unwrap();
        let m = std::fs::metadata(&d).unwrap();
        assert_eq!(m.mode() & 0o777, 0o700);
        ensure_private_dir(&d).unwrap();
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn refuses_a_symlink_a_file_and_a_wide_mode() {
        let target = scratch("target");
        ensure_private_dir(&target).unwrap();
        let link = scratch("link");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        let e = ensure_private_dir(&link).unwrap_err();
        assert!(e.to_string().contains("symbolic link"), "{e}");

        let file = scratch("file");
        std::fs::write(&file, b"x").unwrap();
        assert!(ensure_private_dir(&file)
            .unwrap_err()
            .to_string()
            .contains("not a directory"));

        let wide = scratch("wide");
        std::fs::create_dir(&wide).unwrap();
        std::fs::set_permissions(&wide, std::fs::Permissions::from_mode(0o755)).unwrap();
        assert!(ensure_private_dir(&wide)
            .unwrap_err()
            .to_string()
            .contains("mode 755"));
        // Nothing was changed on the refused entries.
        assert_eq!(std::fs::metadata(&wide).unwrap().mode() & 0o777, 0o755);
        for p in [&link, &file] {
            std::fs::remove_file(p).unwrap();
        }
        for p in [&target, &wide] {
            std::fs::remove_dir_all(p).unwrap();
        }
    }

    #[test]
    fn run_dir_is_private_removed_on_drop_and_swept_when_dead() {
        let base = scratch("runs");
        ensure_private_dir(&base).unwrap();
        let run = RunDir::create_in(&base, "t").unwrap();
        let p = run.path().to_path_buf();
        let iox = run.iox_root().unwrap();
        std::fs::write(iox.join("f"), b"x").unwrap();
        assert_eq!(std::fs::metadata(&p).unwrap().mode() & 0o777, 0o700);
        let name = p.file_name().unwrap().to_str().unwrap().to_owned();
        assert_eq!(run_dir_pid(&name, "t"), Some(std::process::id()));
        assert_eq!(run_dir_pid(&name, "other"), None);
        assert!(dead_runs_in(&base, "t").is_empty(), "our own run is alive");
        drop(run);
        assert!(!p.exists());

        // A run of a process that is gone (a reaped child's pid) is listed.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        let dead = base.join(format!("t-{pid}-1"));
        ensure_private_dir(&dead).unwrap();
        assert_eq!(dead_runs_in(&base, "t"), vec![dead.clone()]);
        remove_run_dir(&dead).unwrap();
        assert!(RunDir::create_in(&base, "bad-tag").is_err());
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn user_dir_is_private_and_stable() {
        let a = user_dir().unwrap();
        assert_eq!(a, user_dir().unwrap());
        check_private(&a).unwrap();
    }
}
