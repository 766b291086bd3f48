//! Real-time plumbing of the incline processes: scheduling setup ([`RtConfig::apply`]),
//! the absolute-deadline periodic loop that paces the controller (500 Hz) and the sim
//! ([`PeriodicLoop`]), the event-driven loop of the estimator and the bridge
//! ([`EventLoop`]), the timer-baseline probe ([`timer_baseline`]) and the process's
//! termination flag.
//!
//! The kernel here is not PREEMPT_RT: SCHED_FIFO keeps other work off the loop's CPU,
//! the `/dev/cpu_dma_latency` hold keeps the CPU out of deep idle states, and the last
//! `spin_us` before a deadline are spun instead of slept to hide the wake-up latency of
//! the timer. Spins stay short (RT throttling stops FIFO threads that use 95% of a
//! CPU), and nothing here busy-polls for messages.

use core::time::Duration;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::Serialize;
use thread_priority::{
    set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy, ThreadPriority,
    ThreadSchedulePolicy,
};

pub use crate::clock::{monotonic_ns, sleep_until_ns, Tick};
use crate::ipc::{IpcError, Message, Subscriber};
pub use crate::sched::{demote_current_thread, pin_to_cpu};
use crate::stats::{LatencySummary, LoopStats};

/// How a real-time thread wants to run. Each field degrades separately: whatever the
/// OS refuses is reported in [`RtReport::warnings`] and the loop runs without it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtConfig {
    /// SCHED_FIFO priority 1..=99; `None` keeps the normal scheduler.
    pub priority: Option<u8>,
    /// CPU to pin the calling thread to; `None` leaves the affinity alone.
    pub cpu: Option<usize>,
    /// mlockall(MCL_CURRENT | MCL_FUTURE) and prefault the stack.
    pub lock_memory: bool,
    /// Hold /dev/cpu_dma_latency at 0 µs while the report lives.
    pub dma_latency_zero: bool,
    /// Spin this long before each deadline instead of sleeping, µs (0..=200).
    pub spin_us: u32,
}

impl Default for RtConfig {
    /// Normal thread, nothing changed.
    fn default() -> Self {
        Self {
            priority: None,
            cpu: None,
            lock_memory: false,
            dma_latency_zero: false,
            spin_us: 0,
        }
    }
}

impl RtConfig {
    /// The setting the incline loops use on this kind of machine: FIFO at `priority`,
    /// dma latency held at 0, 50 µs spin, memory *not* locked. Measured on the 2-vCPU
    /// test VM (`examples/ipc_roundtrip.rs --fifo 80 [--mlock]`): with mlockall in both
    /// processes (even MCL_CURRENT only) a cross-process event round trip went from
    /// ≈20 µs to ≈90 µs p50, while the loops preallocate everything and page-fault
    /// only during warm-up. Set `lock_memory` explicitly where that trade is wanted.
    pub fn realtime(priority: u8, cpu: Option<usize>) -> Self {
        Self {
            priority: Some(priority),
            cpu,
            lock_memory: false,
            dma_latency_zero: true,
            spin_us: 50,
        }
    }

    /// Applies the settings to the calling thread (priority, affinity) and the process
    /// (memory lock, dma latency). Call it at start-up on the loop's thread, and keep
    /// the returned report alive: it holds the dma-latency file open. Refusals are
    /// printed once to stderr as warnings and listed in the report.
    ///
    /// Always sets the thread's timer slack to 1 ns (the default 50 µs slack of normal
    /// threads would otherwise dominate their wake-up lateness). With `priority: None`
    /// the scheduling policy is left as it is; threads inherit policy and affinity
    /// from their creator, so helper threads spawned by an RT thread should call
    /// [`demote_current_thread`].
    pub fn apply(&self) -> RtReport {
        // SAFETY: PR_SET_TIMERSLACK only changes the calling thread's timer slack.
        unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
        let mut report = RtReport {
            requested: *self,
            fifo_priority: None,
            cpu: None,
            memory_locked: false,
            dma_latency_held: false,
            warnings: Vec::new(),
            applied: RtApplied::default(),
            dma_guard: None,
        };
        if let Some(p) = self.priority {
            match set_fifo(p) {
                Ok(()) => report.fifo_priority = Some(p),
                Err(e) => report.warnings.push(format!(
                    "SCHED_FIFO priority {p} not applied ({e}); running on the normal scheduler"
                )),
            }
        }
        if let Some(cpu) = self.cpu {
            match pin_to_cpu(cpu) {
                Ok(()) => report.cpu = Some(cpu),
                Err(e) => report
                    .warnings
                    .push(format!("not pinned to CPU {cpu} ({e}); running unpinned")),
            }
        }
        if self.lock_memory {
            match lock_memory() {
                Ok(()) => {
                    report.memory_locked = true;
                    prefault_stack();
                }
                Err(e) => report.warnings.push(format!(
                    "mlockall failed ({e}); page faults may add latency"
                )),
            }
        }
        if self.dma_latency_zero {
            match DmaLatencyGuard::hold_zero() {
                Ok(g) => {
                    report.dma_latency_held = true;
                    report.dma_guard = Some(g);
                }
                Err(e) => report.warnings.push(format!(
                    "/dev/cpu_dma_latency not held at 0 ({e}); deep C-states may add latency"
                )),
            }
        }
        for w in &report.warnings {
            eprintln!("incline-rt: warning: {w}");
        }
        report.applied =
            RtApplied::query(report.dma_guard.as_ref(), self.spin_us, &report.warnings);
        report
    }
}

/// What [`RtConfig::apply`] achieved. Holds the dma-latency request: dropping the report
/// releases it.
#[derive(Debug, Serialize)]
pub struct RtReport {
    pub requested: RtConfig,
    /// The SCHED_FIFO priority in effect, `None` on the normal scheduler.
    pub fifo_priority: Option<u8>,
    pub cpu: Option<usize>,
    pub memory_locked: bool,
    pub dma_latency_held: bool,
    pub warnings: Vec<String>,
    /// What the kernel says is in effect after the changes (not the request).
    pub applied: RtApplied,
    #[serde(skip)]
    dma_guard: Option<DmaLatencyGuard>,
}

/// The real-time setting in effect for a thread and its process, read back from the
/// kernel (sched_getscheduler/getparam, sched_getaffinity, `VmLck` of
/// /proc/self/status, the value /dev/cpu_dma_latency reports while our request is
/// held). The first six fields carry the same names and meaning as the launcher's
/// per-process summary, so a report can carry this type as it is.
#[derive(Clone, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct RtApplied {
    /// The SCHED_FIFO/SCHED_RR priority in effect, `None` on the normal scheduler.
    pub fifo_priority: Option<u8>,
    /// The one CPU the thread is pinned to, `None` when it may run on several.
    pub cpu: Option<usize>,
    /// True when this process holds a /dev/cpu_dma_latency request and the kernel
    /// reports 0 µs as the effective limit.
    pub dma_latency_held: bool,
    /// True when the kernel counts locked memory for the process (`VmLck` > 0).
    pub memory_locked: bool,
    pub spin_us: u32,
    /// Refusals met while applying (as printed to stderr).
    pub warnings: Vec<String>,
    /// "SCHED_FIFO", "SCHED_OTHER", ...
    pub policy: String,
    /// Kernel priority (1..=99 for FIFO/RR, 0 otherwise) and nice value.
    pub priority: i32,
    pub nice: i32,
    /// Every CPU the thread may run on.
    pub cpus: Vec<usize>,
    /// Locked memory, kB (`VmLck`).
    pub locked_kb: u64,
    /// The effective dma latency limit the kernel reports, µs (`None`: not readable).
    pub dma_latency_us: Option<i32>,
}

impl RtApplied {
    /// Reads the calling thread's setting back from the kernel. `dma` is the request
    /// this process holds, if any (the limit only counts as held with one).
    pub fn query(dma: Option<&DmaLatencyGuard>, spin_us: u32, warnings: &[String]) -> Self {
        let sched = crate::sched::current_sched();
        let realtime = sched.policy == libc::SCHED_FIFO || sched.policy == libc::SCHED_RR;
        let cpus = crate::sched::current_affinity().unwrap_or_default();
        let locked_kb = vm_locked_kb().unwrap_or(0);
        let dma_latency_us = dma.and_then(DmaLatencyGuard::effective_us);
        Self {
            fifo_priority: realtime
                .then(|| u8::try_from(sched.priority).ok())
                .flatten(),
            cpu: (cpus.len() == 1).then(|| cpus[0]),
            dma_latency_held: dma.is_some() && dma_latency_us == Some(0),
            memory_locked: locked_kb > 0,
            spin_us,
            warnings: warnings.to_vec(),
            policy: sched.policy_name().to_owned(),
            priority: sched.priority,
            nice: sched.nice,
            cpus,
            locked_kb,
            dma_latency_us,
        }
    }
}

/// `VmLck` of /proc/self/status, kB.
fn vm_locked_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmLck:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

impl RtReport {
    /// What is in effect (read back from the kernel right after applying).
    pub fn applied(&self) -> &RtApplied {
        &self.applied
    }

    /// True when everything that was asked for is in effect.
    pub fn complete(&self) -> bool {
        self.warnings.is_empty()
    }
}

fn set_fifo(priority: u8) -> Result<(), String> {
    let value = priority.try_into().map_err(|e: String| e)?;
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .map_err(|e| format!("{e:?}"))?;
    // thread-priority reports success for some refusals; ask the kernel.
    // SAFETY: querying the calling thread's policy has no preconditions.
    let policy = unsafe { libc::sched_getscheduler(0) };
    if policy != libc::SCHED_FIFO {
        return Err(format!("kernel reports policy {policy} after the change"));
    }
    Ok(())
}

fn lock_memory() -> Result<(), std::io::Error> {
    // SAFETY: mlockall has no memory-safety preconditions.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Touches 256 KiB of stack so the loop's first deep call does not page-fault.
fn prefault_stack() {
    let mut buf = [0u8; 256 * 1024];
    for i in (0..buf.len()).step_by(4096) {
        // SAFETY: i is in bounds; the volatile write keeps the loop from being removed.
        unsafe { std::ptr::write_volatile(buf.as_mut_ptr().add(i), 1) };
    }
    std::hint::black_box(&buf);
}

/// Keeps `/dev/cpu_dma_latency` open with a 0 µs request (the kernel's PM QoS
/// interface: the request holds while the file is open).
#[derive(Debug)]
pub struct DmaLatencyGuard {
    _file: std::fs::File,
}

impl DmaLatencyGuard {
    pub fn hold_zero() -> Result<Self, std::io::Error> {
        use std::io::Write;
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open("/dev/cpu_dma_latency")?;
        file.write_all(&0i32.to_ne_bytes())?;
        Ok(Self { _file: file })
    }

    /// The effective limit the kernel reports now, µs (a 4-byte read of the file).
    pub fn effective_us(&self) -> Option<i32> {
        use std::io::Read;
        let mut f = std::fs::File::open("/dev/cpu_dma_latency").ok()?;
        let mut b = [0u8; 4];
        f.read_exact(&mut b).ok()?;
        Some(i32::from_ne_bytes(b))
    }
}

/// A fixed-rate loop on absolute deadlines: sleep with clock_nanosleep(TIMER_ABSTIME)
/// to `deadline − spin`, spin to the deadline, return. Late by more than a period, it
/// skips the deadlines that passed and counts them instead of running them in a burst.
#[derive(Clone, Debug)]
pub struct PeriodicLoop {
    period_ns: u64,
    spin_ns: u64,
    next_deadline_ns: Option<u64>,
    ticks: u64,
    missed_total: u64,
}

impl PeriodicLoop {
    /// A loop without spinning; the first deadline is one period after the first
    /// [`PeriodicLoop::wait_next`].
    pub fn new(period: Duration) -> Self {
        Self {
            period_ns: u64::try_from(period.as_nanos()).unwrap_or(u64::MAX).max(1),
            spin_ns: 0,
            next_deadline_ns: None,
            ticks: 0,
            missed_total: 0,
        }
    }

    /// A loop that spins the last `cfg.spin_us` of each period (clamped to a quarter
    /// of the period so a FIFO thread never spins long).
    pub fn with_config(period: Duration, cfg: &RtConfig) -> Self {
        let mut l = Self::new(period);
        l.spin_ns = (u64::from(cfg.spin_us.min(200)) * 1000).min(l.period_ns / 4);
        l
    }

    /// Starts the schedule at `first_deadline_ns` instead of one period from now
    /// (e.g. to phase several loops).
    pub fn start_at(&mut self, first_deadline_ns: u64) {
        self.next_deadline_ns = Some(first_deadline_ns);
    }

    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// When [`Self::wait_next`] will stop sleeping for the next deadline (deadline −
    /// spin), ns; `None` before a schedule exists. A loop may serve events until then.
    pub fn wake_at_ns(&self) -> Option<u64> {
        self.next_deadline_ns
            .map(|d| d.saturating_sub(self.spin_ns))
    }

    /// Ticks served so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// Deadlines skipped so far.
    pub fn missed(&self) -> u64 {
        self.missed_total
    }

    /// Blocks until the next deadline and returns how well it was met. Never
    /// allocates.
    pub fn wait_next(&mut self) -> Tick {
        let period = self.period_ns;
        let mut deadline = match self.next_deadline_ns {
            Some(d) => d,
            None => monotonic_ns() + period,
        };
        let now = monotonic_ns();
        if now < deadline {
            let wake_at = deadline - self.spin_ns;
            if now < wake_at {
                sleep_until_ns(wake_at);
            }
            while monotonic_ns() < deadline {
                std::hint::spin_loop();
            }
        }
        let woke = monotonic_ns();
        let mut missed = 0;
        if woke >= deadline + period {
            missed = (woke - deadline) / period;
            deadline += missed * period;
        }
        self.missed_total += missed;
        self.next_deadline_ns = Some(deadline + period);
        let tick = Tick {
            deadline_ns: deadline,
            woke_ns: woke,
            lateness_ns: woke - deadline,
            missed,
            index: self.ticks,
        };
        self.ticks += 1;
        tick
    }
}

/// One wake-up of an [`EventLoop`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EventWake {
    /// When the wait returned, ns.
    pub woke_ns: u64,
    /// Samples that arrived (0: the timeout passed first).
    pub samples: usize,
}

impl EventWake {
    pub fn timed_out(&self) -> bool {
        self.samples == 0
    }
}

/// The loop shape of the estimator and the bridge: sleep on a subscriber's event with
/// a timeout (so staleness is noticed even when the publisher is dead), never poll.
#[derive(Clone, Copy, Debug)]
pub struct EventLoop {
    timeout: Duration,
    wakes: u64,
    timeouts: u64,
}

impl EventLoop {
    pub fn new(timeout: Duration) -> Self {
        Self {
            timeout,
            wakes: 0,
            timeouts: 0,
        }
    }

    /// Waits for `sub`'s next sample(s) or the timeout.
    pub fn wait<T: Message>(&mut self, sub: &mut Subscriber<T>) -> Result<EventWake, IpcError> {
        let samples = sub.wait(self.timeout)?;
        let wake = EventWake {
            woke_ns: monotonic_ns(),
            samples,
        };
        if wake.timed_out() {
            self.timeouts += 1;
        } else {
            self.wakes += 1;
        }
        Ok(wake)
    }

    /// Waits on several topics, see [`crate::ipc::wait_any`]; `samples` is the bit set
    /// of topics that received something.
    pub fn wait_any(
        &mut self,
        topics: &mut [&mut dyn crate::ipc::Wakeable],
    ) -> Result<EventWake, IpcError> {
        let bits = crate::ipc::wait_any(topics, self.timeout)?;
        let wake = EventWake {
            woke_ns: monotonic_ns(),
            samples: bits as usize,
        };
        if bits == 0 {
            self.timeouts += 1;
        } else {
            self.wakes += 1;
        }
        Ok(wake)
    }

    pub fn wakes(&self) -> u64 {
        self.wakes
    }

    pub fn timeouts(&self) -> u64 {
        self.timeouts
    }
}

/// Measures the machine's timer: a cyclictest-style thread with `cfg`'s priority,
/// pinning, memory lock and dma-latency setting runs the same [`PeriodicLoop`] as the
/// incline loops for `duration` and records the wake-up lateness. The baseline the
/// loop timings are compared with (docs/design.md §6). With `priority: None` the probe runs on
/// the normal scheduler even when the caller is a FIFO thread. Pass `spin_us: 0` for
/// what cyclictest measures (the kernel's wake-up lateness); with a spin the probe
/// measures how well the spin hides it.
pub fn timer_baseline(period: Duration, duration: Duration, cfg: &RtConfig) -> LatencySummary {
    timer_baseline_applied(period, duration, cfg).0
}

/// [`timer_baseline`] and what the probe thread really ran with.
pub fn timer_baseline_applied(
    period: Duration,
    duration: Duration,
    cfg: &RtConfig,
) -> (LatencySummary, RtApplied) {
    let cfg = *cfg;
    let handle = std::thread::Builder::new()
        .name("timer-baseline".into())
        .spawn(move || {
            if cfg.priority.is_none() {
                let _ = demote_current_thread();
            }
            let rt = cfg.apply();
            let mut stats = LoopStats::new(period);
            let mut l = PeriodicLoop::with_config(period, &cfg);
            let end = monotonic_ns() + u64::try_from(duration.as_nanos()).unwrap_or(u64::MAX / 2);
            loop {
                let tick = l.wait_next();
                stats.record_tick(&tick);
                if tick.woke_ns >= end {
                    break;
                }
            }
            (stats.summary().wakeup_lateness_us, rt.applied.clone())
        });
    match handle {
        Ok(h) => h.join().unwrap_or_default(),
        Err(_) => Default::default(),
    }
}

static TERMINATION: AtomicBool = AtomicBool::new(false);

extern "C" fn on_termination_signal(_: libc::c_int) {
    TERMINATION.store(true, Ordering::SeqCst);
}

/// Installs SIGINT/SIGTERM handlers that only set a flag, and returns the flag. Loops
/// check it once per iteration and leave, so every `Drop` (and with it the iceoryx2
/// cleanup) runs.
pub fn termination_flag() -> &'static AtomicBool {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_termination_signal as *const () as libc::sighandler_t;
        libc::sigemptyset(&mut action.sa_mask);
        libc::sigaction(libc::SIGINT, &action, std::ptr::null_mut());
        libc::sigaction(libc::SIGTERM, &action, std::ptr::null_mut());
    }
    &TERMINATION
}

/// True once SIGINT or SIGTERM arrived (after [`termination_flag`]).
pub fn termination_requested() -> bool {
    TERMINATION.load(Ordering::Relaxed)
}
