//! Hand-off from a real-time loop to a normal thread: log lines, statistics snapshots,
//! recording frames. The loop side ([`OffloadSender::send`]) never blocks and never
//! allocates: when the bounded queue is full the item is dropped and counted. The
//! normal thread sleeps in [`OffloadReceiver::recv_timeout`] and does the IO.
//!
//! [`LogLine`] is a fixed-size text buffer that `write!` fills without allocating, so
//! a loop can report something without touching the heap or stderr.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crossbeam::channel::{self, Receiver, RecvTimeoutError, Sender, TryRecvError, TrySendError};

/// Creates a queue for `capacity` items (allocated now, never again).
pub fn offload<T: Send>(capacity: usize) -> (OffloadSender<T>, OffloadReceiver<T>) {
    let (tx, rx) = channel::bounded(capacity.max(1));
    let dropped = Arc::new(AtomicU64::new(0));
    (
        OffloadSender {
            tx,
            dropped: dropped.clone(),
        },
        OffloadReceiver { rx, dropped },
    )
}

/// Real-time end. Cloneable (each clone shares the drop counter).
pub struct OffloadSender<T> {
    tx: Sender<T>,
    dropped: Arc<AtomicU64>,
}

impl<T> Clone for OffloadSender<T> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            dropped: self.dropped.clone(),
        }
    }
}

impl<T> fmt::Debug for OffloadSender<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OffloadSender")
            .field("dropped", &self.dropped())
            .finish()
    }
}

impl<T> OffloadSender<T> {
    /// Queues `item`; false (and the item is dropped and counted) when the queue is
    /// full or the receiver is gone. Never blocks.
    pub fn send(&self, item: T) -> bool {
        match self.tx.try_send(item) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Items dropped so far (all senders).
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// Normal-thread end.
pub struct OffloadReceiver<T> {
    rx: Receiver<T>,
    dropped: Arc<AtomicU64>,
}

impl<T> fmt::Debug for OffloadReceiver<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("OffloadReceiver")
            .field("queued", &self.rx.len())
            .finish()
    }
}

/// Why [`OffloadReceiver::recv_timeout`] returned nothing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Recv {
    Timeout,
    /// Every sender is gone and the queue is empty.
    Closed,
}

impl<T> OffloadReceiver<T> {
    /// Sleeps until an item arrives, `timeout` passes or every sender is gone.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<T, Recv> {
        self.rx.recv_timeout(timeout).map_err(|e| match e {
            RecvTimeoutError::Timeout => Recv::Timeout,
            RecvTimeoutError::Disconnected => Recv::Closed,
        })
    }

    /// Takes an item if one is queued.
    pub fn try_recv(&self) -> Result<T, Recv> {
        self.rx.try_recv().map_err(|e| match e {
            TryRecvError::Empty => Recv::Timeout,
            TryRecvError::Disconnected => Recv::Closed,
        })
    }

    /// Calls `f` for every queued item; returns how many.
    pub fn drain(&self, mut f: impl FnMut(T)) -> usize {
        let mut n = 0;
        while let Ok(item) = self.rx.try_recv() {
            f(item);
            n += 1;
        }
        n
    }

    /// Items the senders dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    pub fn len(&self) -> usize {
        self.rx.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rx.is_empty()
    }
}

/// Capacity of a [`LogLine`], bytes.
pub const LOG_LINE_BYTES: usize = 160;

/// Severity of a [`LogLine`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Debug,
    #[default]
    Info,
    Warn,
    Error,
}

/// A log message built in a real-time loop: fixed-size, `Copy`, filled with `write!`
/// (truncated at [`LOG_LINE_BYTES`] on a character boundary).
#[derive(Clone, Copy)]
pub struct LogLine {
    pub time_ns: u64,
    pub level: Level,
    len: u8,
    truncated: bool,
    buf: [u8; LOG_LINE_BYTES],
}

impl LogLine {
    pub fn new(time_ns: u64, level: Level) -> Self {
        Self {
            time_ns,
            level,
            len: 0,
            truncated: false,
            buf: [0; LOG_LINE_BYTES],
        }
    }

    pub fn as_str(&self) -> &str {
        // Only whole UTF-8 characters are ever copied in.
        std::str::from_utf8(&self.buf[..usize::from(self.len)]).unwrap_or("")
    }

    pub fn truncated(&self) -> bool {
        self.truncated
    }
}

impl fmt::Debug for LogLine {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LogLine")
            .field("time_ns", &self.time_ns)
            .field("text", &self.as_str())
            .finish()
    }
}

impl fmt::Display for LogLine {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())?;
        if self.truncated {
            f.write_str("…")?;
        }
        Ok(())
    }
}

impl fmt::Write for LogLine {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        let used = usize::from(self.len);
        let room = LOG_LINE_BYTES - used;
        let mut take = s.len().min(room);
        while !s.is_char_boundary(take) {
            take -= 1;
        }
        self.buf[used..used + take].copy_from_slice(&s.as_bytes()[..take]);
        self.len = (used + take) as u8;
        if take < s.len() {
            self.truncated = true;
        }
        Ok(())
    }
}
