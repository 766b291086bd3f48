//! The live server: a Foxglove WebSocket server (the Foxglove SDK's) fed through
//! bounded lock-free queues, so a real-time loop never waits for it.
//!
//! Thread model:
//! - callers (any thread, real-time ones included) push into a channel's
//!   `crossbeam::queue::ArrayQueue`: one compare-and-swap, no lock, no allocation,
//!   no syscall; when the queue is full the oldest message is displaced and counted;
//! - one drain thread (`incline-live`) polls the queues every `poll_period`, encodes
//!   (JSON by the caller's encoder, protobuf for the scene), and logs to the SDK's
//!   channels, skipping the encoding while no client subscribes;
//! - the SDK's tokio runtime serves the WebSocket clients (its per-client backlog
//!   drops the oldest messages of a slow client).

use crate::scene::{
    SceneBuilder, SceneConfig, SceneGeometry, SceneMessage, SceneTopic, VehiclePose,
};
use crossbeam::queue::ArrayQueue;
use foxglove::{
    Context, PartialMetadata, RawChannel, Schema, WebSocketServer, WebSocketServerHandle,
};
use incline_runtime::msg::ControllerStatus;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// Where `--live` listens without an address.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

/// Why the live server could not start or a channel could not be added.
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("--live: bad address {given:?}: {reason} (expected HOST:PORT, e.g. {DEFAULT_ADDR})")]
    Addr { given: String, reason: &'static str },
    #[error("--live: cannot start the Foxglove WebSocket server on {addr}: {source}")]
    Start {
        addr: String,
        source: foxglove::FoxgloveError,
    },
    #[error("live channel {topic}: {source}")]
    Channel {
        topic: String,
        source: foxglove::FoxgloveError,
    },
    #[error("live channel {0}: the topic is already taken")]
    DuplicateTopic(String),
    #[error("live: cannot spawn the drain thread: {0}")]
    Spawn(std::io::Error),
}

/// `HOST:PORT` (IPv6 in brackets) to a host and a port; port 0 picks a free one.
pub fn parse_addr(given: &str) -> Result<(String, u16), LiveError> {
    let bad = |reason| LiveError::Addr {
        given: given.to_string(),
        reason,
    };
    let (host, port) = given.rsplit_once(':').ok_or_else(|| bad("no port"))?;
    let port: u16 = port
        .parse()
        .map_err(|_| bad("the port is not a number 0..=65535"))?;
    let host = match host.strip_prefix('[').and_then(|h| h.strip_suffix(']')) {
        Some(v6) if v6.parse::<std::net::Ipv6Addr>().is_ok() => v6,
        Some(_) => return Err(bad("not an IPv6 address in brackets")),
        None if host.contains(':') => return Err(bad("an IPv6 address needs brackets")),
        None => host,
    };
    if host.is_empty() {
        return Err(bad("no host"));
    }
    if host.chars().any(|c| c.is_whitespace() || c == '/') {
        return Err(bad("not a host name"));
    }
    Ok((host.to_string(), port))
}

/// How the live server runs.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveConfig {
    /// `HOST:PORT` to listen on.
    pub addr: String,
    /// Server name shown by Foxglove.
    pub name: String,
    /// Messages each channel's queue holds before displacing the oldest.
    pub queue_capacity: usize,
    /// How often the drain thread empties the queues.
    pub poll_period: Duration,
    /// The SDK's per-client backlog, messages.
    pub client_backlog: usize,
}

impl Default for LiveConfig {
    fn default() -> Self {
        LiveConfig {
            addr: DEFAULT_ADDR.to_string(),
            name: "incline".to_string(),
            queue_capacity: 1024,
            poll_period: Duration::from_millis(2),
            client_backlog: 4096,
        }
    }
}

/// Counters of one channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChannelStats {
    pub topic: String,
    /// Messages handed to the SDK (to every subscribed client).
    pub logged: u64,
    /// Messages taken off the queue while no client subscribed.
    pub unsubscribed: u64,
    /// Messages displaced from a full queue (the caller never waited).
    pub dropped: u64,
}

#[derive(Debug, Default)]
struct Counters {
    logged: AtomicU64,
    unsubscribed: AtomicU64,
    dropped: AtomicU64,
}

impl Counters {
    fn stats(&self, topic: &str) -> ChannelStats {
        ChannelStats {
            topic: topic.to_string(),
            logged: self.logged.load(Ordering::Relaxed),
            unsubscribed: self.unsubscribed.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
        }
    }
}

/// Work the drain thread does for one channel (or the scene's set).
trait Source: Send {
    /// Empties the queue; returns how many messages it took.
    fn drain(&mut self) -> usize;
    fn stats(&self) -> Vec<ChannelStats>;
}

/// The sending end of a typed channel: copies `T` into the queue; the drain thread
/// encodes it. Cheap to clone; every clone feeds the same channel.
pub struct Tap<T> {
    queue: Arc<ArrayQueue<(u64, T)>>,
    counters: Arc<Counters>,
}

impl<T> Clone for Tap<T> {
    fn clone(&self) -> Self {
        Tap {
            queue: self.queue.clone(),
            counters: self.counters.clone(),
        }
    }
}

impl<T> std::fmt::Debug for Tap<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tap")
            .field("len", &self.queue.len())
            .field("capacity", &self.queue.capacity())
            .finish()
    }
}

impl<T: Copy> Tap<T> {
    /// Queues `msg`, received at `log_time_ns`. Never blocks: returns false when the
    /// queue was full and the oldest message was displaced (counted as dropped).
    #[inline]
    pub fn send(&self, log_time_ns: u64, msg: &T) -> bool {
        match self.queue.force_push((log_time_ns, *msg)) {
            None => true,
            Some(_) => {
                self.counters.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Messages displaced so far.
    pub fn dropped(&self) -> u64 {
        self.counters.dropped.load(Ordering::Relaxed)
    }
}

struct TypedSource<T> {
    queue: Arc<ArrayQueue<(u64, T)>>,
    counters: Arc<Counters>,
    encode: fn(&T, &mut Vec<u8>),
    channel: Arc<RawChannel>,
    buf: Vec<u8>,
}

impl<T: Send> Source for TypedSource<T> {
    fn drain(&mut self) -> usize {
        let mut n = 0;
        while let Some((t, m)) = self.queue.pop() {
            n += 1;
            if self.channel.has_sinks() {
                self.buf.clear();
                (self.encode)(&m, &mut self.buf);
                self.channel
                    .log_with_meta(&self.buf, PartialMetadata::with_log_time(t));
                self.counters.logged.fetch_add(1, Ordering::Relaxed);
            } else {
                self.counters.unsubscribed.fetch_add(1, Ordering::Relaxed);
            }
        }
        n
    }
    fn stats(&self) -> Vec<ChannelStats> {
        vec![self.counters.stats(self.channel.topic())]
    }
}

/// The sending end of a channel of pre-encoded bytes: the caller writes into one of a
/// fixed pool of buffers (no allocation while a message fits the buffer's capacity).
#[derive(Clone)]
pub struct BytesTap {
    full: Arc<ArrayQueue<(u64, Vec<u8>)>>,
    free: Arc<ArrayQueue<Vec<u8>>>,
    counters: Arc<Counters>,
}

impl std::fmt::Debug for BytesTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BytesTap")
            .field("queued", &self.full.len())
            .finish()
    }
}

impl BytesTap {
    /// Queues the bytes `write` puts into a pooled buffer (cleared first). Never
    /// blocks: returns false (counted as dropped, `write` not called) when every
    /// buffer is in flight.
    pub fn send_with(&self, log_time_ns: u64, write: impl FnOnce(&mut Vec<u8>)) -> bool {
        let Some(mut buf) = self.free.pop() else {
            self.counters.dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        };
        buf.clear();
        write(&mut buf);
        // As many buffers as queue slots: a buffer taken from the pool always fits.
        let displaced = self.full.force_push((log_time_ns, buf));
        debug_assert!(displaced.is_none());
        true
    }

    /// Queues a copy of `bytes`.
    pub fn send(&self, log_time_ns: u64, bytes: &[u8]) -> bool {
        self.send_with(log_time_ns, |b| b.extend_from_slice(bytes))
    }

    pub fn dropped(&self) -> u64 {
        self.counters.dropped.load(Ordering::Relaxed)
    }
}

struct BytesSource {
    full: Arc<ArrayQueue<(u64, Vec<u8>)>>,
    free: Arc<ArrayQueue<Vec<u8>>>,
    counters: Arc<Counters>,
    channel: Arc<RawChannel>,
}

impl Source for BytesSource {
    fn drain(&mut self) -> usize {
        let mut n = 0;
        while let Some((t, buf)) = self.full.pop() {
            n += 1;
            if self.channel.has_sinks() {
                self.channel
                    .log_with_meta(&buf, PartialMetadata::with_log_time(t));
                self.counters.logged.fetch_add(1, Ordering::Relaxed);
            } else {
                self.counters.unsubscribed.fetch_add(1, Ordering::Relaxed);
            }
            let _ = self.free.push(buf);
        }
        n
    }
    fn stats(&self) -> Vec<ChannelStats> {
        vec![self.counters.stats(self.channel.topic())]
    }
}

/// What the scene is fed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SceneInput {
    Vehicle(VehiclePose),
    Status(ControllerStatus),
    /// A phase index, at ns.
    Phase(u64, u8),
}

/// The sending end of the scene: vehicle poses, controller statuses and phases go
/// through one queue to the drain thread, which builds the scene at its rate.
#[derive(Debug, Clone)]
pub struct SceneTap(Tap<SceneInput>);

impl SceneTap {
    /// A vehicle pose (truth, estimate or mocap), received at `log_time_ns`.
    #[inline]
    pub fn vehicle(&self, log_time_ns: u64, v: &VehiclePose) -> bool {
        self.0.send(log_time_ns, &SceneInput::Vehicle(*v))
    }
    #[inline]
    pub fn status(&self, log_time_ns: u64, s: &ControllerStatus) -> bool {
        self.0.send(log_time_ns, &SceneInput::Status(*s))
    }
    /// A phase (sent every step or on change: the log line is written on change).
    #[inline]
    pub fn phase(&self, log_time_ns: u64, phase_index: u8) -> bool {
        self.0
            .send(log_time_ns, &SceneInput::Phase(log_time_ns, phase_index))
    }
    pub fn dropped(&self) -> u64 {
        self.0.dropped()
    }
}

struct SceneSource {
    queue: Arc<ArrayQueue<(u64, SceneInput)>>,
    counters: Arc<Counters>,
    builder: SceneBuilder,
    channels: Vec<(SceneTopic, Arc<RawChannel>, Arc<Counters>)>,
    out: Vec<SceneMessage>,
    buf: Vec<u8>,
}

impl Source for SceneSource {
    fn drain(&mut self) -> usize {
        let mut n = 0;
        while let Some((t, input)) = self.queue.pop() {
            n += 1;
            // Inputs count as logged once the builder took them.
            self.counters.logged.fetch_add(1, Ordering::Relaxed);
            self.out.clear();
            match input {
                SceneInput::Vehicle(v) => self.builder.vehicle(&v, &mut self.out),
                SceneInput::Status(s) => self.builder.status(&s, &mut self.out),
                SceneInput::Phase(at, p) => self.builder.phase(at, p, &mut self.out),
            }
            for m in &self.out {
                let topic = m.topic();
                let Some((_, ch, counters)) = self.channels.iter().find(|c| c.0 == topic) else {
                    continue;
                };
                if ch.has_sinks() {
                    self.buf.clear();
                    m.encode(&mut self.buf);
                    ch.log_with_meta(&self.buf, PartialMetadata::with_log_time(t));
                    counters.logged.fetch_add(1, Ordering::Relaxed);
                } else {
                    counters.unsubscribed.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        n
    }
    fn stats(&self) -> Vec<ChannelStats> {
        let mut v = vec![self.counters.stats("scene input")];
        v.extend(self.channels.iter().map(|(_, ch, c)| c.stats(ch.topic())));
        v
    }
}

type Sources = Arc<Mutex<Vec<Box<dyn Source>>>>;

/// A running live server. Stop it with [`stop`](Self::stop) (dropping it stops it too).
pub struct LiveServer {
    ctx: Arc<Context>,
    handle: Option<WebSocketServerHandle>,
    sources: Sources,
    topics: Mutex<Vec<String>>,
    stop: Arc<AtomicBool>,
    drain: Option<JoinHandle<()>>,
    queue_capacity: usize,
    port: u16,
}

impl std::fmt::Debug for LiveServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveServer")
            .field("port", &self.port)
            .finish_non_exhaustive()
    }
}

impl LiveServer {
    /// Starts the WebSocket server on `cfg.addr` and the drain thread.
    pub fn start(cfg: &LiveConfig) -> Result<Self, LiveError> {
        let (host, port) = parse_addr(&cfg.addr)?;
        let ctx = Context::new();
        let handle = WebSocketServer::new()
            .name(cfg.name.clone())
            .bind(host, port)
            .context(&ctx)
            .message_backlog_size(cfg.client_backlog.max(16))
            .start_blocking()
            .map_err(|source| LiveError::Start {
                addr: cfg.addr.clone(),
                source,
            })?;
        let port = handle.port();
        let sources: Sources = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let drain = {
            let sources = sources.clone();
            let stop = stop.clone();
            let period = cfg.poll_period.max(Duration::from_micros(100));
            std::thread::Builder::new()
                .name("incline-live".to_string())
                .spawn(move || drain_loop(&sources, &stop, period))
                .map_err(LiveError::Spawn)?
        };
        Ok(LiveServer {
            ctx,
            handle: Some(handle),
            sources,
            topics: Mutex::new(Vec::new()),
            stop,
            drain: Some(drain),
            queue_capacity: cfg.queue_capacity.max(2),
            port,
        })
    }

    /// The port it listens on (the chosen one when the address gave port 0).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// Connected WebSocket clients.
    pub fn client_count(&self) -> usize {
        self.handle.as_ref().map_or(0, |h| h.client_count())
    }

    fn claim(&self, topic: &str) -> Result<(), LiveError> {
        let mut topics = self.topics.lock().unwrap_or_else(|e| e.into_inner());
        if topics.iter().any(|t| t == topic) {
            return Err(LiveError::DuplicateTopic(topic.to_string()));
        }
        topics.push(topic.to_string());
        Ok(())
    }

    fn raw_channel(
        &self,
        topic: &str,
        schema: Schema,
        message_encoding: &str,
    ) -> Result<Arc<RawChannel>, LiveError> {
        self.claim(topic)?;
        self.ctx
            .channel_builder(topic)
            .schema(schema)
            .message_encoding(message_encoding)
            .build_raw()
            .map_err(|source| LiveError::Channel {
                topic: topic.to_string(),
                source,
            })
    }

    fn add(&self, s: Box<dyn Source>) {
        self.sources
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(s);
    }

    /// A JSON channel of `T`: `encode` (e.g. the recorder's `to_json::<T>`) runs on
    /// the drain thread; `json_schema` is the type's JSON Schema named `schema_name`.
    pub fn json_channel<T: Copy + Send + 'static>(
        &self,
        topic: &str,
        schema_name: &str,
        json_schema: &[u8],
        encode: fn(&T, &mut Vec<u8>),
    ) -> Result<Tap<T>, LiveError> {
        let schema = Schema::new(schema_name, "jsonschema", json_schema.to_vec());
        let channel = self.raw_channel(topic, schema, "json")?;
        let queue = Arc::new(ArrayQueue::new(self.queue_capacity));
        let counters = Arc::new(Counters::default());
        self.add(Box::new(TypedSource {
            queue: queue.clone(),
            counters: counters.clone(),
            encode,
            channel,
            buf: Vec::with_capacity(2048),
        }));
        Ok(Tap { queue, counters })
    }

    /// A channel of bytes the caller encodes (`message_encoding` e.g. `json`, with a
    /// schema of `schema_encoding`, e.g. `jsonschema`). Each of the pool's buffers
    /// starts with `buffer_bytes` of capacity.
    pub fn bytes_channel(
        &self,
        topic: &str,
        schema_name: &str,
        schema_encoding: &str,
        schema: &[u8],
        message_encoding: &str,
        buffer_bytes: usize,
    ) -> Result<BytesTap, LiveError> {
        let schema = Schema::new(schema_name, schema_encoding, schema.to_vec());
        let channel = self.raw_channel(topic, schema, message_encoding)?;
        let n = self.queue_capacity;
        let full = Arc::new(ArrayQueue::new(n));
        let free = Arc::new(ArrayQueue::new(n));
        for _ in 0..n {
            let _ = free.push(Vec::with_capacity(buffer_bytes));
        }
        let counters = Arc::new(Counters::default());
        self.add(Box::new(BytesSource {
            full: full.clone(),
            free: free.clone(),
            counters: counters.clone(),
            channel,
        }));
        Ok(BytesTap {
            full,
            free,
            counters,
        })
    }

    /// The scene channels ([`SceneTopic::ALL`]) and their tap.
    pub fn scene(&self, geometry: SceneGeometry, cfg: SceneConfig) -> Result<SceneTap, LiveError> {
        let mut channels = Vec::new();
        for topic in SceneTopic::ALL {
            let ch = self.raw_channel(topic.name(), topic.schema(), "protobuf")?;
            channels.push((topic, ch, Arc::new(Counters::default())));
        }
        let queue = Arc::new(ArrayQueue::new(self.queue_capacity));
        let counters = Arc::new(Counters::default());
        self.add(Box::new(SceneSource {
            queue: queue.clone(),
            counters: counters.clone(),
            builder: SceneBuilder::new(geometry, cfg),
            channels,
            out: Vec::with_capacity(16),
            buf: Vec::with_capacity(8192),
        }));
        Ok(SceneTap(Tap { queue, counters }))
    }

    /// Every channel's counters.
    pub fn stats(&self) -> Vec<ChannelStats> {
        self.sources
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .flat_map(|s| s.stats())
            .collect()
    }

    /// Drains what is queued, stops the drain thread and the server (clients are
    /// disconnected); returns the final counters.
    pub fn stop(mut self) -> Vec<ChannelStats> {
        self.shutdown();
        self.stats()
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(d) = self.drain.take() {
            let _ = d.join();
        }
        if let Some(h) = self.handle.take() {
            h.stop().wait_blocking();
        }
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn drain_loop(sources: &Sources, stop: &AtomicBool, period: Duration) {
    loop {
        let stopping = stop.load(Ordering::Acquire);
        {
            let mut s = sources.lock().unwrap_or_else(|e| e.into_inner());
            for src in s.iter_mut() {
                src.drain();
            }
        }
        if stopping {
            return;
        }
        std::thread::sleep(period);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_or_name_what_is_wrong() {
        assert_eq!(
            parse_addr("127.0.0.1:8765").unwrap(),
            ("127.0.0.1".into(), 8765)
        );
        assert_eq!(parse_addr("[::1]:9000").unwrap(), ("::1".into(), 9000));
        assert_eq!(parse_addr("localhost:0").unwrap(), ("localhost".into(), 0));
        for bad in [
            "127.0.0.1",
            ":8765",
            "h:99999",
            "h:x",
            "a b:1",
            "::1:80",
            "[x]:80",
        ] {
            let e = parse_addr(bad).unwrap_err().to_string();
            assert!(e.starts_with("--live: bad address"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_full_queue_displaces_the_oldest_and_counts_it_without_blocking() {
        let live = LiveServer::start(&LiveConfig {
            addr: "127.0.0.1:0".into(),
            queue_capacity: 8,
            poll_period: Duration::from_secs(2),
            ..Default::default()
        })
        .unwrap();
        let tap = live
            .json_channel("/x", "x", b"{}", |v: &u64, out| {
                out.extend_from_slice(v.to_string().as_bytes())
            })
            .unwrap();
        let bytes = live
            .bytes_channel("/y", "y", "jsonschema", b"{}", "json", 8)
            .unwrap();
        // The drain thread sleeps for 2 s after its first pass (which may have run).
        std::thread::sleep(Duration::from_millis(50));
        let sent: usize = (0..100u64).filter(|k| tap.send(*k, k)).count();
        let sent_bytes = (0..100u64).filter(|k| bytes.send(*k, b"1")).count();
        assert_eq!(sent, 8);
        assert_eq!(tap.dropped(), 92);
        assert_eq!(sent_bytes, 8);
        assert_eq!(bytes.dropped(), 92);
        let stats = live.stop();
        // Stopping drains what was queued (nobody subscribed).
        let x = stats.iter().find(|s| s.topic == "/x").unwrap();
        assert_eq!((x.unsubscribed, x.logged, x.dropped), (8, 0, 92));
    }

    #[test]
    fn a_taken_port_is_a_clear_error() {
        let a = LiveServer::start(&LiveConfig {
            addr: "127.0.0.1:0".into(),
            ..Default::default()
        })
        .unwrap();
        let e = LiveServer::start(&LiveConfig {
            addr: format!("127.0.0.1:{}", a.port()),
            ..Default::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("cannot start"), "{e}");
    }
}
