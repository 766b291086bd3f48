//! Typed zero-copy topics over iceoryx2 shared memory (docs/design.md §5): the pipes between
//! the sim, estimator, controller and bridge processes.
//!
//! Every process opens one [`Context`] with the run's service prefix. A topic is a
//! pair of iceoryx2 services with the same name `"{prefix}/{topic}"`: a
//! publish-subscribe service carrying the message and an event service that wakes
//! subscribers, so nobody busy-polls. A [`Publisher`] stamps the header
//! (`publish_time_ns`, `seq`) and never blocks (safe overflow: a slow subscriber loses
//! the oldest samples, it never stalls the publisher). A [`Subscriber`] keeps only the
//! newest value ([`Subscriber::latest`]), counts sequence gaps and reports staleness
//! against its timeout.
//!
//! Isolation and cleanup: the iceoryx2 configuration is built in code (nothing is read
//! from the working directory), and its file prefix is derived from the service prefix,
//! so two runs (or two tests) never share a file. iceoryx2 keeps its node and service
//! bookkeeping under a private per-user root ([`default_root`], or the run's own with
//! [`Context::with_root`]; never the shared `/tmp/iceoryx2`) and the shared-memory segments under
//! [`SHM_DIR`]; [`leftover_files`] lists what a prefix still owns, [`cleanup_stale`]
//! removes what dead processes of a prefix left behind, and [`Context::new`] does the
//! same before it creates its node.
//!
//! Ports of `ipc::Service` are not `Send`: create every [`Publisher`] and
//! [`Subscriber`] on the thread that uses it.

use core::fmt::Debug;
use core::mem::ManuallyDrop;
use core::time::Duration;
use std::path::{Path, PathBuf};

use iceoryx2::config::Config;
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierNotifyError};
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::{
    ipc, BackpressureStrategy, CallbackProgression, FileDescriptorBased, FileName, Node,
    NodeBuilder, NodeName, SemanticString, ServiceName, SignalHandlingMode, ZeroCopySend,
};

use crate::clock::monotonic_ns;
use crate::msg::{
    AutopilotText, ControllerStatus, GroundTruth, Header, ImuSample, LinkStatus, MocapPose,
    MotorCommand, OperatorCommand, StateEstimate, Topic, WireType,
};
use crate::private_dir;

/// iceoryx2 0.10's own default root (node monitors, node details, service
/// descriptions, event sockets). Shared by every user of the machine and owned by
/// the first (mode 750), so incline does not use it: see [`default_root`].
pub const IOX_ROOT_DIR: &str = "/tmp/iceoryx2";

/// Environment variable naming the iceoryx2 root of a run (a private directory,
/// e.g. `RunDir::iox_root`): the launcher sets it for its children so every
/// process of the run agrees without an extra argument.
pub const ROOT_ENV: &str = "INCLINE_IPC_ROOT";

/// The iceoryx2 root the string-prefix API uses: [`ROOT_ENV`] when set, else
/// `private_dir::user_dir()/iox`; created 0700 and refused when it is not a private
/// directory of ours.
pub fn default_root() -> Result<PathBuf, IpcError> {
    let root = match std::env::var_os(ROOT_ENV) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => private_dir::user_dir()
            .map_err(|e| IpcError::Root {
                path: PathBuf::from("<user dir>"),
                reason: e.to_string(),
            })?
            .join("iox"),
    };
    if !root.is_absolute() {
        return Err(IpcError::Root {
            path: root,
            reason: "must be an absolute path".into(),
        });
    }
    private_dir::ensure_private_dir(&root).map_err(|e| IpcError::Root {
        path: root.clone(),
        reason: e.to_string(),
    })?;
    Ok(root)
}
/// Where iceoryx2 0.10 (Linux) puts shared-memory segments (`shm_open`).
pub const SHM_DIR: &str = "/dev/shm";

/// Errors of the shared-memory layer. Hot-path variants carry iceoryx2's `Copy` error
/// enums, so failing there never allocates.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    #[error("invalid service prefix {prefix:?}: {reason}")]
    Prefix {
        prefix: String,
        reason: &'static str,
    },
    #[error("iceoryx2 root {path:?}: {reason}")]
    Root { path: PathBuf, reason: String },
    #[error("invalid topic {topic:?}: {reason}")]
    Topic { topic: String, reason: String },
    #[error("iceoryx2 node for prefix {prefix:?}: {reason}")]
    Node { prefix: String, reason: String },
    #[error("iceoryx2 service {service:?}: {reason}")]
    Service { service: String, reason: String },
    #[error("iceoryx2 port on {service:?}: {reason}")]
    Port { service: String, reason: String },
    #[error("cannot loan a sample: {0:?}")]
    Loan(LoanError),
    #[error("cannot send a sample: {0:?}")]
    Send(SendError),
    #[error("cannot receive a sample: {0:?}")]
    Receive(ReceiveError),
    #[error("cannot notify subscribers: {0:?}")]
    Notify(NotifierNotifyError),
    #[error("waiting for an event failed: {0:?}")]
    Wait(ListenerWaitError),
    #[error("poll() on event sockets failed: errno {0}")]
    Poll(i32),
    #[error("at most {max} topics can be waited on together, got {got}")]
    TooManyTopics { max: usize, got: usize },
}

/// A wire type that can travel over a topic: pinned name and layout
/// ([`WireType`], iceoryx2's `ZeroCopySend`) and a [`Header`] the publisher stamps.
pub trait Message: WireType + ZeroCopySend + Debug {
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
}

macro_rules! message {
    ($($t:ty),*) => {$(
        impl Message for $t {
            fn header(&self) -> &Header {
                &self.header
            }
            fn header_mut(&mut self) -> &mut Header {
                &mut self.header
            }
        }
    )*};
}
message!(
    MocapPose,
    ImuSample,
    StateEstimate,
    MotorCommand,
    GroundTruth,
    LinkStatus,
    ControllerStatus,
    OperatorCommand,
    AutopilotText
);

/// Settings of one topic. The process that creates a service fixes them for everybody
/// (iceoryx2: the creator's settings win, openers must not ask for more), so every
/// process uses the same values: [`TopicConfig::default`] unless a topic needs more.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TopicConfig {
    /// Samples a subscriber can hold before the oldest is overwritten (>= 1). The
    /// loops only want the newest; a recorder wants all, also the burst a sim
    /// publishes when it catches up after a stall (16: 32 ms of the 500 Hz topics).
    pub subscriber_buffer: usize,
    /// Samples a late-joining subscriber receives on connection (0..=buffer).
    pub history: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Processes that may hold the service open at the same time.
    pub max_nodes: usize,
}

impl Default for TopicConfig {
    fn default() -> Self {
        Self {
            subscriber_buffer: 16,
            history: 1,
            max_publishers: 2,
            max_subscribers: 8,
            max_nodes: 16,
        }
    }
}

/// A run prefix no other run or test shares: `"{tag}-{pid}-{nanos}"`.
pub fn unique_prefix(tag: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    format!("{tag}-{}-{}", std::process::id(), nanos % 1_000_000_000_000)
}

/// The iceoryx2 file prefix of a service prefix: every file of the run starts with it.
pub fn iox_file_prefix(service_prefix: &str) -> Result<String, IpcError> {
    let bad = |reason| IpcError::Prefix {
        prefix: service_prefix.to_owned(),
        reason,
    };
    if service_prefix.is_empty() {
        return Err(bad("empty"));
    }
    if service_prefix.len() > 100 {
        return Err(bad("longer than 100 bytes"));
    }
    if !service_prefix
        .bytes()
        .all(|c| c.is_ascii_alphanumeric() || b"-_.".contains(&c))
    {
        return Err(bad(
            "only ASCII letters, digits, '-', '_' and '.' are allowed",
        ));
    }
    Ok(format!("{service_prefix}_"))
}

/// Longest root path plus iceoryx2 file prefix (`"{service_prefix}_"`), bytes.
/// iceoryx2 0.10 puts each event socket at `{root}/{file prefix}{id}.event` with an id
/// of up to 39 decimal digits, and a unix socket path has at most 107 bytes:
/// 107 − 1 − 39 − 6 = 61. Beyond it the listener fails with `ResourceCreationFailed`
/// depending on the id, so it is refused up front. A run under its own root
/// (`RunDir::iox_root`) can use a short prefix: the root already isolates it.
pub const MAX_ROOT_AND_FILE_PREFIX: usize = 61;

/// The iceoryx2 configuration of a run under [`default_root`].
pub fn iox_config(service_prefix: &str) -> Result<Config, IpcError> {
    iox_config_in(&default_root()?, service_prefix)
}

/// The iceoryx2 configuration of a run, built in code (iceoryx2 0.10 would otherwise
/// look for a config file relative to the working directory): root `root` (node and
/// service bookkeeping, event sockets), shared memory in [`SHM_DIR`], the run's file
/// prefix, dead-node cleanup on. Every process of a run must use the same root and
/// prefix; the service's creator fixes the service settings for all.
pub fn iox_config_in(root: &Path, service_prefix: &str) -> Result<Config, IpcError> {
    let file_prefix = iox_file_prefix(service_prefix)?;
    let mut config = Config::default();
    let root_str = root.to_str().ok_or_else(|| IpcError::Root {
        path: root.to_path_buf(),
        reason: "not UTF-8".into(),
    })?;
    let iox_root =
        iceoryx2::prelude::Path::new(root_str.as_bytes()).map_err(|e| IpcError::Root {
            path: root.to_path_buf(),
            reason: format!("not a valid iceoryx2 path ({e:?}; at most 255 bytes)"),
        })?;
    if root_str.len() + file_prefix.len() > MAX_ROOT_AND_FILE_PREFIX {
        return Err(IpcError::Root {
            path: root.to_path_buf(),
            reason: format!(
                "root ({} bytes) and file prefix {file_prefix:?} ({} bytes) exceed {MAX_ROOT_AND_FILE_PREFIX} bytes: \
                 iceoryx2's event sockets under the root would pass the 108-byte unix socket path limit; \
                 use a shorter root or prefix",
                root_str.len(),
                file_prefix.len()
            ),
        });
    }
    config.global.set_root_path(&iox_root);
    config.global.prefix = FileName::new(file_prefix.as_bytes()).map_err(|e| IpcError::Prefix {
        prefix: service_prefix.to_owned(),
        reason: if matches!(
            e,
            iceoryx2::prelude::SemanticStringError::ExceedsMaximumLength
        ) {
            "too long for iceoryx2"
        } else {
            "not a valid iceoryx2 file name"
        },
    })?;
    config.global.node.cleanup_dead_nodes_on_creation = true;
    config.global.node.cleanup_dead_nodes_on_destruction = true;
    config.global.service.cleanup_dead_nodes_on_open = true;
    Ok(config)
}

/// What a stale-resource sweep found.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct CleanupReport {
    pub alive: u64,
    /// Dead nodes whose resources were removed.
    pub removed: u64,
    /// Dead or inaccessible nodes that could not be removed.
    pub failed: u64,
}

/// Removes everything that dead processes of `service_prefix` left behind (nodes,
/// their ports in the services, services nobody holds anymore). Safe to call while
/// other processes of the run are alive: only dead nodes are touched. The launcher
/// calls it after a child crashed; [`Context::new`] calls it too.
pub fn cleanup_stale(service_prefix: &str) -> Result<CleanupReport, IpcError> {
    cleanup_stale_in(&default_root()?, service_prefix)
}

/// [`cleanup_stale`] under the iceoryx2 root `root`.
pub fn cleanup_stale_in(root: &Path, service_prefix: &str) -> Result<CleanupReport, IpcError> {
    let config = iox_config_in(root, service_prefix)?;
    let mut report = CleanupReport::default();
    Node::<ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(view) => match view.try_remove_stale_resources() {
                Ok(()) => report.removed += 1,
                Err(_) => report.failed += 1,
            },
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => report.failed += 1,
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Node {
        prefix: service_prefix.to_owned(),
        reason: format!("{e:?}"),
    })?;
    if report.alive == 0 {
        remove_id_segment_if_unused_in(root, service_prefix)?;
    }
    Ok(report)
}

/// Service prefixes starting with `tag` that have iceoryx2 files on this machine,
/// found from the node monitors under [`default_root`]`/nodes` and the id segments in
/// [`SHM_DIR`] (the file prefix is `"{service_prefix}_"`; prefixes made by
/// [`unique_prefix`] contain no `_`).
pub fn prefixes_on_disk(tag: &str) -> Vec<String> {
    match default_root() {
        Ok(root) => prefixes_on_disk_in(&root, tag),
        Err(_) => Vec::new(),
    }
}

/// [`prefixes_on_disk`] under the iceoryx2 root `root`.
pub fn prefixes_on_disk_in(root: &Path, tag: &str) -> Vec<String> {
    let mut found = Vec::new();
    let dirs = [root.join("nodes"), PathBuf::from(SHM_DIR)];
    for dir in &dirs {
        let Ok(entries) = std::fs::read_dir(dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if !name.starts_with(tag) {
                continue;
            }
            if let Some((prefix, _)) = name.split_once('_') {
                if iox_file_prefix(prefix).is_ok() && !found.iter().any(|p| p == prefix) {
                    found.push(prefix.to_owned());
                }
            }
        }
    }
    found.sort();
    found
}

/// [`cleanup_stale`] for every prefix starting with `tag` (see [`prefixes_on_disk`]):
/// what the launcher runs at start to remove the remains of earlier runs that were
/// killed as a whole. Live runs are not touched.
pub fn cleanup_stale_runs(tag: &str) -> Result<CleanupReport, IpcError> {
    cleanup_stale_runs_in(&default_root()?, tag)
}

/// [`cleanup_stale_runs`] under the iceoryx2 root `root`.
pub fn cleanup_stale_runs_in(root: &Path, tag: &str) -> Result<CleanupReport, IpcError> {
    let mut total = CleanupReport::default();
    for prefix in prefixes_on_disk_in(root, tag) {
        let r = cleanup_stale_in(root, &prefix)?;
        total.alive += r.alive;
        total.removed += r.removed;
        total.failed += r.failed;
    }
    Ok(total)
}

/// Process ids of the live and the dead nodes of a prefix (for the launcher and tests).
pub fn list_nodes(service_prefix: &str) -> Result<(Vec<u32>, Vec<u32>), IpcError> {
    list_nodes_in(&default_root()?, service_prefix)
}

/// [`list_nodes`] under the iceoryx2 root `root`.
pub fn list_nodes_in(root: &Path, service_prefix: &str) -> Result<(Vec<u32>, Vec<u32>), IpcError> {
    let config = iox_config_in(root, service_prefix)?;
    let (mut alive, mut dead) = (Vec::new(), Vec::new());
    let pid =
        |d: &Option<iceoryx2::node::NodeDetails>| d.as_ref().map(|d| d.process_id().value() as u32);
    Node::<ipc::Service>::list(&config, |state| {
        match &state {
            NodeState::Alive(v) => alive.extend(pid(v.details())),
            NodeState::Dead(v) => dead.extend(pid(v.details())),
            _ => {}
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Node {
        prefix: service_prefix.to_owned(),
        reason: format!("{e:?}"),
    })?;
    Ok((alive, dead))
}

/// Every file under [`default_root`] and [`SHM_DIR`] whose name starts with the
/// prefix's iceoryx2 file prefix: empty once all processes of a run have exited
/// cleanly (or their leftovers were removed by [`cleanup_stale`]).
pub fn leftover_files(service_prefix: &str) -> Result<Vec<PathBuf>, IpcError> {
    leftover_files_in(&default_root()?, service_prefix)
}

/// [`leftover_files`] under the iceoryx2 root `root`.
pub fn leftover_files_in(root: &Path, service_prefix: &str) -> Result<Vec<PathBuf>, IpcError> {
    let file_prefix = iox_file_prefix(service_prefix)?;
    let mut found = Vec::new();
    collect_prefixed(root, &file_prefix, 3, &mut found);
    collect_prefixed(Path::new(SHM_DIR), &file_prefix, 0, &mut found);
    found.sort();
    Ok(found)
}

fn collect_prefixed(dir: &Path, prefix: &str, depth: u32, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            out.push(path.clone());
        }
        if depth > 0 && entry.file_type().map(|t| t.is_dir()).unwrap_or(false) {
            collect_prefixed(&path, prefix, depth - 1, out);
        }
    }
}

/// Removes the run directories of `tag` (see `private_dir::RunDir`) whose launcher
/// is gone: first what their processes left in shared memory (dead nodes of every
/// prefix under the run's iceoryx2 root), then the directory. Returns the directories removed.
/// Runs with a live launcher are not touched.
pub fn sweep_dead_runs(tag: &str) -> Result<Vec<PathBuf>, IpcError> {
    let base = private_dir::runs_dir().map_err(|e| IpcError::Root {
        path: PathBuf::from("<runs dir>"),
        reason: e.to_string(),
    })?;
    sweep_dead_runs_in(&base, tag)
}

/// Prefixes with node files under `root/nodes`.
fn node_prefixes_in(root: &Path) -> Vec<String> {
    let mut found: Vec<String> = Vec::new();
    if let Ok(entries) = std::fs::read_dir(root.join("nodes")) {
        for entry in entries.flatten() {
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if let Some((prefix, _)) = name.split_once('_') {
                if iox_file_prefix(prefix).is_ok() && !found.iter().any(|p| p == prefix) {
                    found.push(prefix.to_owned());
                }
            }
        }
    }
    found
}

/// [`sweep_dead_runs`] under another base directory.
pub fn sweep_dead_runs_in(base: &Path, tag: &str) -> Result<Vec<PathBuf>, IpcError> {
    let mut removed = Vec::new();
    for run in private_dir::dead_runs_in(base, tag) {
        let iox = run.join(private_dir::IOX_SUBDIR);
        // Only prefixes with node files under this root: an id segment in SHM_DIR
        // alone could belong to a run under another root.
        let prefixes = if iox.is_dir() {
            node_prefixes_in(&iox)
        } else {
            Vec::new()
        };
        // Best effort: a node still alive (a child that outlived its launcher) keeps
        // the directory.
        let mut alive = 0;
        for prefix in &prefixes {
            alive += cleanup_stale_in(&iox, prefix).map_or(0, |r| r.alive);
        }
        if alive > 0 {
            continue;
        }
        if private_dir::remove_run_dir(&run).is_ok() {
            // With the run's root gone no node of its prefixes is left, also when a
            // dead node's files could not be removed one by one (a process killed
            // while creating its node): their id segments go too.
            for prefix in &prefixes {
                let _ = remove_id_segments(prefix);
            }
            removed.push(run);
        }
    }
    Ok(removed)
}

/// One process's membership in a run: an iceoryx2 node with the run's configuration.
/// Dropping it (after the ports made from it) removes the node's files; services are
/// removed by the last process that leaves them.
pub struct Context {
    // Dropped by hand in `Drop`, before the run's id segment is looked at.
    node: ManuallyDrop<Node<ipc::Service>>,
    root: PathBuf,
    prefix: String,
    startup_cleanup: CleanupReport,
}

impl Debug for Context {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Context")
            .field("prefix", &self.prefix)
            .finish_non_exhaustive()
    }
}

impl Context {
    /// Joins the run `service_prefix` (see [`unique_prefix`]) after removing what dead
    /// processes of the same run left behind.
    pub fn new(service_prefix: &str) -> Result<Context, IpcError> {
        Self::with_name(service_prefix, "incline")
    }

    /// Like [`Context::new`] with a node name (shown by iceoryx2 tools and
    /// [`list_nodes`]), e.g. the process name.
    pub fn with_name(service_prefix: &str, node_name: &str) -> Result<Context, IpcError> {
        Self::with_root(&default_root()?, service_prefix, node_name)
    }

    /// Joins the run `service_prefix` whose iceoryx2 root is `root` (a private
    /// directory, e.g. `private_dir::RunDir::iox_root`; created 0700 if missing,
    /// refused if it is not ours and private).
    pub fn with_root(
        root: &Path,
        service_prefix: &str,
        node_name: &str,
    ) -> Result<Context, IpcError> {
        private_dir::ensure_private_dir(root).map_err(|e| IpcError::Root {
            path: root.to_path_buf(),
            reason: e.to_string(),
        })?;
        let config = iox_config_in(root, service_prefix)?;
        let startup_cleanup = cleanup_stale_in(root, service_prefix)?;
        let node_err = |reason: String| IpcError::Node {
            prefix: service_prefix.to_owned(),
            reason,
        };
        let name = NodeName::new(node_name)
            .map_err(|e| node_err(format!("node name {node_name:?}: {e:?}")))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            // Signals belong to the process main (see rt::termination_flag), not iceoryx2.
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| node_err(format!("{e:?}")))?;
        Ok(Context {
            node: ManuallyDrop::new(node),
            root: root.to_path_buf(),
            prefix: service_prefix.to_owned(),
            startup_cleanup,
        })
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The iceoryx2 root this context lives under.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Dead nodes found and removed when this context was created.
    pub fn startup_cleanup(&self) -> CleanupReport {
        self.startup_cleanup
    }

    /// `"{prefix}/{topic}"`.
    pub fn service_name(&self, topic: &str) -> String {
        format!("{}/{topic}", self.prefix)
    }

    fn names(&self, topic: &str) -> Result<(String, ServiceName), IpcError> {
        if topic.is_empty() || topic.contains(char::is_whitespace) {
            return Err(IpcError::Topic {
                topic: topic.to_owned(),
                reason: "empty or contains whitespace".into(),
            });
        }
        let full = self.service_name(topic);
        let name = ServiceName::new(&full).map_err(|e| IpcError::Topic {
            topic: topic.to_owned(),
            reason: format!("{e:?}"),
        })?;
        Ok((full, name))
    }

    fn services<T: Message>(
        &self,
        topic: &str,
        cfg: &TopicConfig,
    ) -> Result<(String, PubSubService<T>, EventService), IpcError> {
        let (full, name) = self.names(topic)?;
        let svc_err = |reason: String| IpcError::Service {
            service: full.clone(),
            reason,
        };
        let pubsub = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(cfg.subscriber_buffer.max(1))
            .history_size(cfg.history.min(cfg.subscriber_buffer.max(1)))
            .subscriber_max_borrowed_samples(2)
            .max_publishers(cfg.max_publishers)
            .max_subscribers(cfg.max_subscribers)
            .max_nodes(cfg.max_nodes)
            .open_or_create()
            .map_err(|e| svc_err(format!("publish-subscribe of {}: {e:?}", T::TYPE_NAME)))?;
        let event = self
            .node
            .service_builder(&name)
            .event()
            .max_notifiers(cfg.max_publishers)
            .max_listeners(cfg.max_subscribers)
            .max_nodes(cfg.max_nodes)
            .open_or_create()
            .map_err(|e| svc_err(format!("event: {e:?}")))?;
        Ok((full, pubsub, event))
    }

    /// A publisher on a typed topic (see [`crate::msg::topics`]) with
    /// [`TopicConfig::default`]: the message type comes from the topic.
    pub fn publisher_for<T: Message>(&self, topic: Topic<T>) -> Result<Publisher<T>, IpcError> {
        self.publisher_with(topic.name(), &TopicConfig::default())
    }

    pub fn publisher_for_with<T: Message>(
        &self,
        topic: Topic<T>,
        cfg: &TopicConfig,
    ) -> Result<Publisher<T>, IpcError> {
        self.publisher_with(topic.name(), cfg)
    }

    /// A subscriber on a typed topic, stale `stale_after` after the newest sample.
    pub fn subscriber_for<T: Message>(
        &self,
        topic: Topic<T>,
        stale_after: Duration,
    ) -> Result<Subscriber<T>, IpcError> {
        self.subscriber_with(topic.name(), stale_after, &TopicConfig::default())
    }

    pub fn subscriber_for_with<T: Message>(
        &self,
        topic: Topic<T>,
        stale_after: Duration,
        cfg: &TopicConfig,
    ) -> Result<Subscriber<T>, IpcError> {
        self.subscriber_with(topic.name(), stale_after, cfg)
    }

    /// [`Context::passive_subscriber`] on a typed topic.
    pub fn passive_subscriber_for<T: Message>(
        &self,
        topic: Topic<T>,
        stale_after: Duration,
    ) -> Result<Subscriber<T>, IpcError> {
        self.passive_subscriber(topic.name(), stale_after)
    }

    /// A publisher on `topic` with [`TopicConfig::default`].
    pub fn publisher<T: Message>(&self, topic: &str) -> Result<Publisher<T>, IpcError> {
        self.publisher_with(topic, &TopicConfig::default())
    }

    pub fn publisher_with<T: Message>(
        &self,
        topic: &str,
        cfg: &TopicConfig,
    ) -> Result<Publisher<T>, IpcError> {
        let (service, pubsub, event) = self.services::<T>(topic, cfg)?;
        let port_err = |reason: String| IpcError::Port {
            service: service.clone(),
            reason,
        };
        let port = pubsub
            .publisher_builder()
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(|e| port_err(format!("publisher: {e:?}")))?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| port_err(format!("notifier: {e:?}")))?;
        Ok(Publisher {
            port,
            notifier,
            seq: 0,
            sent: 0,
            _pubsub: pubsub,
            _event: event,
            service,
        })
    }

    /// A subscriber on `topic` that calls its value stale `stale_after` after the
    /// newest sample was published.
    pub fn subscriber<T: Message>(
        &self,
        topic: &str,
        stale_after: Duration,
    ) -> Result<Subscriber<T>, IpcError> {
        self.subscriber_with(topic, stale_after, &TopicConfig::default())
    }

    pub fn subscriber_with<T: Message>(
        &self,
        topic: &str,
        stale_after: Duration,
        cfg: &TopicConfig,
    ) -> Result<Subscriber<T>, IpcError> {
        self.make_subscriber(topic, stale_after, cfg, true)
    }

    /// A subscriber without an event listener: publishers do not wake it (their
    /// notify costs nothing extra); it is read by polling ([`Subscriber::drain_each`]
    /// on the caller's own period) and cannot be waited on. For passive taps such as
    /// a recorder, which must not add to the real-time loops' publish cost.
    pub fn passive_subscriber<T: Message>(
        &self,
        topic: &str,
        stale_after: Duration,
    ) -> Result<Subscriber<T>, IpcError> {
        self.make_subscriber(topic, stale_after, &TopicConfig::default(), false)
    }

    fn make_subscriber<T: Message>(
        &self,
        topic: &str,
        stale_after: Duration,
        cfg: &TopicConfig,
        wakeable: bool,
    ) -> Result<Subscriber<T>, IpcError> {
        let (service, pubsub, event) = self.services::<T>(topic, cfg)?;
        let port_err = |reason: String| IpcError::Port {
            service: service.clone(),
            reason,
        };
        let port = pubsub
            .subscriber_builder()
            .buffer_size(cfg.subscriber_buffer.max(1))
            .create()
            .map_err(|e| port_err(format!("subscriber: {e:?}")))?;
        let listener = if wakeable {
            Some(
                event
                    .listener_builder()
                    .create()
                    .map_err(|e| port_err(format!("listener: {e:?}")))?,
            )
        } else {
            None
        };
        Ok(Subscriber {
            port,
            listener,
            stale_after_ns: u64::try_from(stale_after.as_nanos()).unwrap_or(u64::MAX),
            newest: None,
            unread: false,
            last_seq: 0,
            received: 0,
            missed: 0,
            restarts: 0,
            _pubsub: pubsub,
            _event: event,
            service,
        })
    }
}

impl Drop for Context {
    /// Removes the node (iceoryx2 removes its files, and every service this was the
    /// last user of, once the ports made from it are gone too) and, when it was the
    /// run's last node, the run's node-id segment.
    fn drop(&mut self) {
        // SAFETY: the node is not used after this point.
        unsafe { ManuallyDrop::drop(&mut self.node) };
        let _ = remove_id_segment_if_unused_in(&self.root, &self.prefix);
    }
}

/// iceoryx2 keeps a small persistent segment per file prefix (`…node.<version>.global_mgmt`
/// in [`SHM_DIR`], the node-id counter) that it never removes itself. Removes it when
/// no node of the prefix exists anymore; returns whether it did.
pub fn remove_id_segment_if_unused(service_prefix: &str) -> Result<bool, IpcError> {
    remove_id_segment_if_unused_in(&default_root()?, service_prefix)
}

/// [`remove_id_segment_if_unused`] under the iceoryx2 root `root`.
pub fn remove_id_segment_if_unused_in(root: &Path, service_prefix: &str) -> Result<bool, IpcError> {
    let config = iox_config_in(root, service_prefix)?;
    let mut nodes = 0u64;
    Node::<ipc::Service>::list(&config, |_| {
        nodes += 1;
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Node {
        prefix: service_prefix.to_owned(),
        reason: format!("{e:?}"),
    })?;
    if nodes > 0 {
        return Ok(false);
    }
    remove_id_segments(service_prefix)
}

/// Removes the prefix's id segments from [`SHM_DIR`], whatever nodes exist; returns
/// whether it removed one.
fn remove_id_segments(service_prefix: &str) -> Result<bool, IpcError> {
    let file_prefix = iox_file_prefix(service_prefix)?;
    let mut removed = false;
    if let Ok(entries) = std::fs::read_dir(SHM_DIR) {
        for entry in entries.flatten() {
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if name.starts_with(&file_prefix) && name.ends_with(".global_mgmt") {
                removed |= std::fs::remove_file(entry.path()).is_ok();
            }
        }
    }
    Ok(removed)
}

type PubSubService<T> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>;
type EventService = iceoryx2::service::port_factory::event::PortFactory<ipc::Service>;

/// Publishes one message type on one topic. Not `Send`: create it on its thread.
pub struct Publisher<T: Message> {
    port: iceoryx2::port::publisher::Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    seq: u64,
    sent: u64,
    _pubsub: PubSubService<T>,
    _event: EventService,
    service: String,
}

impl<T: Message> Debug for Publisher<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Publisher")
            .field("service", &self.service)
            .field("seq", &self.seq)
            .finish()
    }
}

impl<T: Message> Publisher<T> {
    /// Stamps `header.seq` (1, 2, ...) and `header.publish_time_ns` (now), writes the
    /// message into a loaned shared-memory sample, sends it and wakes the topic's
    /// listeners. `header.sample_time_ns` is the caller's (the sensor sample's time).
    /// Never blocks and never allocates; returns the sequence number used.
    pub fn publish(&mut self, msg: T) -> Result<u64, IpcError> {
        let now = monotonic_ns();
        self.publish_at(msg, now)
    }

    /// [`Publisher::publish`] with an explicit publish time (ns, CLOCK_MONOTONIC).
    pub fn publish_at(&mut self, mut msg: T, publish_time_ns: u64) -> Result<u64, IpcError> {
        let seq = self.seq + 1;
        let header = msg.header_mut();
        header.seq = seq;
        header.publish_time_ns = publish_time_ns;
        let sample = self.port.loan_uninit().map_err(IpcError::Loan)?;
        sample.write_payload(msg).send().map_err(IpcError::Send)?;
        self.seq = seq;
        self.sent += 1;
        self.notifier.notify().map_err(IpcError::Notify)?;
        Ok(seq)
    }

    /// Sequence number of the last message sent (0: none yet).
    pub fn seq(&self) -> u64 {
        self.seq
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}

/// The newest value of a topic with its age.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fresh<T> {
    pub msg: T,
    /// now − `header.publish_time_ns`, ns (0 if the clock went backwards).
    pub age_ns: u64,
    /// True when this value arrived since the previous `latest`/`take_new` call.
    pub is_new: bool,
}

/// Receives one message type on one topic, keeping only the newest value.
/// Not `Send`: create it on its thread.
pub struct Subscriber<T: Message> {
    port: iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>,
    /// `None` for a passive subscriber (nobody wakes it).
    listener: Option<Listener<ipc::Service>>,
    stale_after_ns: u64,
    newest: Option<T>,
    unread: bool,
    last_seq: u64,
    received: u64,
    missed: u64,
    restarts: u64,
    _pubsub: PubSubService<T>,
    _event: EventService,
    service: String,
}

impl<T: Message> Debug for Subscriber<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Subscriber")
            .field("service", &self.service)
            .field("received", &self.received)
            .field("missed", &self.missed)
            .finish()
    }
}

impl<T: Message> Subscriber<T> {
    /// Takes every pending sample, keeps the newest and counts sequence gaps. Returns
    /// how many samples arrived. Never blocks, never allocates.
    pub fn drain(&mut self) -> Result<usize, IpcError> {
        self.drain_each(|_| {})
    }

    /// [`Self::drain`], handing every pending sample to `f` in arrival order first
    /// (for consumers that want all of them, not only the newest).
    pub fn drain_each(&mut self, mut f: impl FnMut(&T)) -> Result<usize, IpcError> {
        let mut n = 0;
        while let Some(sample) = self.port.receive().map_err(IpcError::Receive)? {
            let msg = *sample.payload();
            drop(sample);
            f(&msg);
            let seq = msg.header().seq;
            if seq <= self.last_seq && self.last_seq != 0 {
                // The publisher restarted (its sequence began again).
                self.restarts += 1;
            } else if self.last_seq != 0 && seq > self.last_seq + 1 {
                self.missed += seq - self.last_seq - 1;
            }
            self.last_seq = seq;
            self.newest = Some(msg);
            self.unread = true;
            self.received += 1;
            n += 1;
        }
        Ok(n)
    }

    /// The newest value unless it is older than the stale timeout; `None` when nothing
    /// was ever received or the value is stale. Drains first.
    pub fn latest(&mut self) -> Result<Option<Fresh<T>>, IpcError> {
        self.latest_each(|_| {})
    }

    /// [`Self::latest`], handing every pending sample to `f` in arrival order first.
    pub fn latest_each(&mut self, f: impl FnMut(&T)) -> Result<Option<Fresh<T>>, IpcError> {
        self.drain_each(f)?;
        Ok(self.fresh_at(monotonic_ns()))
    }

    /// The newest value at `now_ns` unless it is stale (does not drain; `is_new` says
    /// whether it arrived since the last `latest`/`take_new`, and is not reset).
    pub fn peek_fresh(&self, now_ns: u64) -> Option<Fresh<T>> {
        let msg = self.newest?;
        let age_ns = now_ns.saturating_sub(msg.header().publish_time_ns);
        (age_ns <= self.stale_after_ns).then_some(Fresh {
            msg,
            age_ns,
            is_new: self.unread,
        })
    }

    /// The newest value only if it arrived since the last call and is not stale.
    pub fn take_new(&mut self) -> Result<Option<Fresh<T>>, IpcError> {
        self.drain()?;
        if !self.unread {
            return Ok(None);
        }
        Ok(self.fresh_at(monotonic_ns()))
    }

    fn fresh_at(&mut self, now_ns: u64) -> Option<Fresh<T>> {
        let msg = self.newest?;
        let is_new = core::mem::replace(&mut self.unread, false);
        let age_ns = now_ns.saturating_sub(msg.header().publish_time_ns);
        (age_ns <= self.stale_after_ns).then_some(Fresh {
            msg,
            age_ns,
            is_new,
        })
    }

    /// True when nothing was received yet or the newest value is older than the
    /// timeout at `now_ns` (does not drain).
    pub fn is_stale(&self, now_ns: u64) -> bool {
        match &self.newest {
            None => true,
            Some(m) => now_ns.saturating_sub(m.header().publish_time_ns) > self.stale_after_ns,
        }
    }

    /// Sleeps until the topic's publisher signals a new sample or `timeout` passes,
    /// then drains. Returns the number of samples that arrived (0 on timeout).
    /// Wake-ups for samples that were already drained are absorbed, so 0 really means
    /// that nothing arrived within `timeout`. A passive subscriber has nothing to
    /// sleep on: it polls every millisecond.
    pub fn wait(&mut self, timeout: Duration) -> Result<usize, IpcError> {
        self.wait_each(timeout, |_| {})
    }

    /// [`Self::wait`], handing every sample that arrived to `f` in arrival order (for
    /// a loop that consumes each sample, not only the newest).
    pub fn wait_each(
        &mut self,
        timeout: Duration,
        mut f: impl FnMut(&T),
    ) -> Result<usize, IpcError> {
        let deadline_ns =
            monotonic_ns().saturating_add(u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX));
        loop {
            if self.port.has_samples().unwrap_or(false) {
                self.consume_events()?;
                return self.drain_each(&mut f);
            }
            let now = monotonic_ns();
            if now >= deadline_ns {
                return Ok(0);
            }
            let Some(listener) = self.listener.as_ref() else {
                std::thread::sleep(Duration::from_nanos(deadline_ns - now).min(PASSIVE_POLL));
                continue;
            };
            match listener.timed_wait(|_| {}, Duration::from_nanos(deadline_ns - now)) {
                Ok(_) => {}
                // A signal (e.g. the termination request): let the caller look.
                Err(ListenerWaitError::InterruptSignal) => return self.drain_each(&mut f),
                Err(e) => return Err(IpcError::Wait(e)),
            }
            let n = self.drain_each(&mut f)?;
            if n > 0 {
                return Ok(n);
            }
        }
    }

    /// [`Subscriber::wait`] with an absolute deadline (ns, CLOCK_MONOTONIC): the shape
    /// of a loop woken by each fresh sample with its period as a deadline, e.g. the
    /// controller on the estimate (`deadline = last wake + period`; 0 samples means
    /// the deadline passed without one, so the caller runs its stale handling). The
    /// sleep is the listener's event socket with the remaining time as its timeout
    /// (no polling, no allocation); a deadline already past only drains.
    pub fn wait_until(&mut self, deadline_ns: u64) -> Result<usize, IpcError> {
        self.wait_until_each(deadline_ns, |_| {})
    }

    /// [`Self::wait_until`], handing every sample that arrived to `f` in arrival order.
    pub fn wait_until_each(
        &mut self,
        deadline_ns: u64,
        mut f: impl FnMut(&T),
    ) -> Result<usize, IpcError> {
        let now = monotonic_ns();
        if now >= deadline_ns {
            self.consume_events()?;
            return self.drain_each(&mut f);
        }
        self.wait_each(Duration::from_nanos(deadline_ns - now), f)
    }

    fn consume_events(&self) -> Result<(), IpcError> {
        match self.listener.as_ref() {
            Some(l) => l.try_wait(|_| {}).map(|_| ()).map_err(IpcError::Wait),
            None => Ok(()),
        }
    }

    pub fn set_stale_after(&mut self, stale_after: Duration) {
        self.stale_after_ns = u64::try_from(stale_after.as_nanos()).unwrap_or(u64::MAX);
    }

    /// Samples received so far.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Samples skipped according to the sequence numbers (overwritten in the buffer or
    /// published while nobody listened).
    pub fn missed(&self) -> u64 {
        self.missed
    }

    /// How often the publisher's sequence started again (a restarted process).
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// Sequence number of the newest sample (0: none).
    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    pub fn service(&self) -> &str {
        &self.service
    }
}

/// Something [`wait_any`] can sleep on: a subscriber's event socket.
pub trait Wakeable {
    fn event_fd(&self) -> i32;
    /// Consumes pending wake-ups and drains the topic; returns the samples that arrived.
    fn on_wake(&mut self) -> Result<usize, IpcError>;
}

impl<T: Message> Wakeable for Subscriber<T> {
    /// −1 for a passive subscriber (poll(2) ignores it: it never wakes the wait).
    fn event_fd(&self) -> i32 {
        // SAFETY: only read for poll(); the listener owns the descriptor and outlives
        // this call.
        self.listener
            .as_ref()
            .map_or(-1, |l| unsafe { l.file_descriptor().native_handle() })
    }

    fn on_wake(&mut self) -> Result<usize, IpcError> {
        self.consume_events()?;
        self.drain()
    }
}

/// How often [`Subscriber::wait`] looks at a passive subscriber.
const PASSIVE_POLL: Duration = Duration::from_millis(1);

/// Most topics [`wait_any`] takes at once.
pub const MAX_WAIT_TOPICS: usize = 8;

/// [`wait_any`] with the timeout at nanosecond resolution: for a loop that sleeps on
/// its events until shortly before a deadline. Never allocates. Drains only the
/// topics whose socket signalled (none after a timeout).
pub fn wait_any_precise(
    topics: &mut [&mut dyn Wakeable],
    timeout: Duration,
) -> Result<u32, IpcError> {
    wait_on_events(topics, timeout, true)
}

/// Sleeps (poll(2) on the event sockets, no busy polling, no allocation) until at
/// least one of `topics` signals or `timeout` passes. Every topic is drained
/// afterwards; bit `i` of the result is set when topic `i` received samples.
pub fn wait_any(topics: &mut [&mut dyn Wakeable], timeout: Duration) -> Result<u32, IpcError> {
    // Round up so a sub-millisecond timeout still sleeps instead of spinning.
    let ms = Duration::from_millis(
        u64::try_from(timeout.as_micros().div_ceil(1000)).unwrap_or(u64::MAX),
    );
    wait_on_events(topics, ms, false)
}

/// ppoll(2) on the topics' event sockets for `timeout`, then drains every topic, or
/// with `only_signalled` those whose socket signalled (passive subscribers have no
/// socket: only a full drain looks at them).
fn wait_on_events(
    topics: &mut [&mut dyn Wakeable],
    timeout: Duration,
    only_signalled: bool,
) -> Result<u32, IpcError> {
    if topics.len() > MAX_WAIT_TOPICS {
        return Err(IpcError::TooManyTopics {
            max: MAX_WAIT_TOPICS,
            got: topics.len(),
        });
    }
    let mut fds = [libc::pollfd {
        fd: -1,
        events: 0,
        revents: 0,
    }; MAX_WAIT_TOPICS];
    for (slot, t) in fds.iter_mut().zip(topics.iter()) {
        *slot = libc::pollfd {
            fd: t.event_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
    }
    let ts = libc::timespec {
        tv_sec: libc::time_t::try_from(timeout.as_secs()).unwrap_or(libc::time_t::MAX),
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    // SAFETY: fds points to `topics.len()` initialised pollfd entries on our stack;
    // ts lives across the call; a null sigmask keeps the thread's mask.
    let rc = unsafe {
        libc::ppoll(
            fds.as_mut_ptr(),
            topics.len() as libc::nfds_t,
            &ts,
            std::ptr::null(),
        )
    };
    if rc < 0 {
        let errno = std::io::Error::last_os_error().raw_os_error().unwrap_or(0);
        if errno != libc::EINTR {
            return Err(IpcError::Poll(errno));
        }
    }
    if rc == 0 && only_signalled {
        return Ok(0);
    }
    let mut woken = 0u32;
    for (i, (t, fd)) in topics.iter_mut().zip(&fds).enumerate() {
        if (!only_signalled || fd.revents != 0) && t.on_wake()? > 0 {
            woken |= 1 << i;
        }
    }
    Ok(woken)
}
