//! `incline up --record` and `--live`: every shared-memory topic of a real run into
//! MCAP and/or the live view, with the channels, schemas and metadata of
//! `incline sim --record`:
//! - a passive listener inside the launcher: passive subscribers (no event
//!   listener), so the processes' publishes cost what they cost without it;
//! - the *tap* thread (low SCHED_FIFO, below every node) drains every topic each
//!   [`TAP_PERIOD`] into a bounded queue; the *writer* thread encodes, derives the
//!   plot's channels (`/truth/flat`, `/tether`, `/control`, `/phase`, `/reference`)
//!   and the 3D scene, and hands them to its [`Sink`]s (the file, the live view's
//!   queues);
//! - loss is counted per topic ([`TopicStats::missed`], gaps in sequence numbers);
//! - log times are the samples' `sample_time_ns`; `time_origin_ns` is the mission start.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc};
use std::thread::JoinHandle;
use std::time::Duration;

use incline_controller::allocation::Allocator;
use incline_controller::Phase;
use incline_runtime::ipc::{Context, IpcError, Message, Subscriber};
use incline_runtime::msg::{
    AutopilotText, ControllerStatus, GroundTruth, ImuSample, LinkStatus, MocapPose, MotorCommand,
    StateEstimate,
};
use incline_runtime::offload::{offload, OffloadReceiver, OffloadSender, Recv};
use incline_runtime::rt::RtConfig;
use nalgebra::{Matrix3, UnitQuaternion, Vector3, Vector4};
use serde::Serialize;

use super::mcap::{scene_geometry, RecordError, Recorder, METADATA_NAME};
use super::schema::{ControlSample, FlatState, PhaseChange, ReferenceSample, TetherSample};
use super::sink::Sink;
use crate::config::Config;
use crate::live::LiveSink;
use incline_live::VehiclePose;
use incline_runtime::msg::topics;

/// SCHED_FIFO priority of the tap thread: below the sim (70), estimator (75),
/// controller (80) and bridge (60).
pub const DEFAULT_PRIORITY: u8 = 20;
/// How often the tap takes what arrived: an eighth of the subscriber buffer at
/// the fastest topic (16 samples of the 1 kHz truth).
pub const TAP_PERIOD: Duration = Duration::from_millis(2);
/// Samples the writer may fall behind before the tap drops (and counts) them: about
/// 5 s of every topic together.
const QUEUE_CAPACITY: usize = 16_384;
/// How long [`spawn`] waits for the tap's subscribers.
const READY_TIMEOUT: Duration = Duration::from_secs(10);

/// Why the recorder could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error("recorder thread: {0}")]
    Thread(String),
}

/// How [`spawn`] runs the recorder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RecorderOptions {
    /// SCHED_FIFO priority of the tap thread; `None`: normal scheduler.
    pub priority: Option<u8>,
    /// The topic the bridge publishes the autopilot's IMU on (channel `/autopilot/imu`).
    pub autopilot_imu_topic: String,
    /// Draw the 3D scene's vehicle and tether from the estimate (`incline fly`: a
    /// vehicle has no ground truth); otherwise from the truth.
    pub scene_from_estimate: bool,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            priority: Some(DEFAULT_PRIORITY),
            autopilot_imu_topic: topics::IMU_AUTOPILOT.name().into(),
            scene_from_estimate: false,
        }
    }
}

/// One shared-memory topic's bookkeeping. Without publisher restarts,
/// `before_start + written + missed == last_seq`, and `last_seq` is the number the
/// publisher sent when the recording ended.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct TopicStats {
    /// Samples written to the file.
    pub written: u64,
    /// Published after the recorder's first sample of the topic but not written.
    pub missed: u64,
    /// Of `missed`: overwritten in the subscriber buffer before the tap woke
    /// (`Subscriber::missed`).
    pub overwritten: u64,
    /// Of `missed`: dropped because the writer fell [`QUEUE_CAPACITY`] behind.
    pub queue_dropped: u64,
    /// Published before the recorder subscribed (sequence number of its first sample
    /// minus one).
    pub before_start: u64,
    /// Sequence number of the newest sample seen.
    pub last_seq: u64,
    /// How often the publisher's sequence began again (a restarted process); the
    /// samples its successor sent before the first one seen count as `missed`.
    pub restarts: u64,
}

/// What a finished recording holds (the `recording` entry of the `up` report).
#[derive(Clone, Debug, Default, Serialize)]
pub struct RecordStats {
    pub path: PathBuf,
    /// Per shared-memory topic, by MCAP channel (`/mocap`, `/truth`, ...).
    pub topics: BTreeMap<String, TopicStats>,
    /// Sum of `missed` over the topics.
    pub missed: u64,
    /// Messages in the file, derived channels included.
    pub messages: u64,
    pub file_bytes: u64,
    /// Tap thread passes (one per [`TAP_PERIOD`]).
    pub wakes: u64,
    /// CPU time of the tap and the writer thread, s (from /proc schedstat).
    pub tap_cpu_s: f64,
    pub writer_cpu_s: f64,
    /// Mission start the time axis is relative to, CLOCK_MONOTONIC ns (0: never set).
    pub time_origin_ns: u64,
}

impl RecordStats {
    /// `"…, N messages, M missed, X MB"`: the line `incline up` prints.
    pub fn summary_line(&self) -> String {
        let per_topic: Vec<String> = self
            .topics
            .iter()
            .filter(|(_, s)| s.written + s.missed > 0)
            .map(|(t, s)| format!("{t} {}", s.written))
            .collect();
        format!(
            "{}: {} messages ({}), {} missed, {:.1} MB, recorder CPU {:.2} s",
            self.path.display(),
            self.messages,
            per_topic.join(", "),
            self.missed,
            self.file_bytes as f64 / 1e6,
            self.tap_cpu_s + self.writer_cpu_s
        )
    }
}

/// A sample on its way from the tap to the writer.
#[derive(Clone, Copy, Debug)]
enum Sample {
    Mocap(MocapPose),
    Imu(ImuSample),
    AutopilotImu(ImuSample),
    Estimate(StateEstimate),
    Command(MotorCommand),
    Truth(GroundTruth),
    Link(LinkStatus),
    Status(ControllerStatus),
    AutopilotText(AutopilotText),
}

/// The channel of the autopilot's IMU (as the bridge relays it).
pub const AUTOPILOT_IMU_CHANNEL: &str = "/autopilot/imu";

/// MCAP channel of each tapped topic, in the tap's order.
const CHANNELS: [&str; 9] = [
    "/mocap",
    "/imu",
    AUTOPILOT_IMU_CHANNEL,
    "/estimate",
    "/motor_command",
    "/truth",
    "/link_status",
    "/controller_status",
    AUTOPILOT_STATUSTEXT_CHANNEL,
];

/// The channel of the autopilot's STATUSTEXTs (every one the bridge received).
pub const AUTOPILOT_STATUSTEXT_CHANNEL: &str = "/autopilot/statustext";

/// One topic of the tap: its subscriber and sequence bookkeeping.
struct Tap<T: Message> {
    sub: Subscriber<T>,
    wrap: fn(T) -> Sample,
    stats: TopicStats,
}

impl<T: Message + Copy> Tap<T> {
    fn new(ctx: &Context, topic: &str, wrap: fn(T) -> Sample) -> Result<Self, IpcError> {
        Ok(Tap {
            // Never stale: the recorder wants every sample, however old.
            sub: ctx.passive_subscriber::<T>(topic, Duration::MAX)?,
            wrap,
            stats: TopicStats::default(),
        })
    }

    /// Queues every sample that arrived since the last take; accounts for the ones
    /// it never saw.
    fn take(&mut self, queue: &OffloadSender<Sample>) -> Result<(), IpcError> {
        let (s, wrap) = (&mut self.stats, self.wrap);
        self.sub.drain_each(|msg| {
            let seq = msg.header().seq;
            if s.last_seq == 0 {
                s.before_start = seq.saturating_sub(1);
            } else if seq <= s.last_seq {
                s.restarts += 1;
                s.missed += seq.saturating_sub(1);
            } else {
                s.missed += seq - s.last_seq - 1;
            }
            s.last_seq = seq;
            if queue.send(wrap(*msg)) {
                s.written += 1;
            } else {
                s.queue_dropped += 1;
                s.missed += 1;
            }
        })?;
        Ok(())
    }

    fn finish(mut self) -> TopicStats {
        self.stats.overwritten = self.sub.missed();
        self.stats
    }
}

struct TapReport {
    topics: [TopicStats; 9],
    wakes: u64,
    cpu_s: f64,
}

struct WriterReport {
    messages: u64,
    cpu_s: f64,
}

/// A running recorder; [`RecorderHandle::finish`] ends it and returns the statistics.
#[derive(Debug)]
pub struct RecorderHandle {
    /// Empty without a file (live view only).
    path: PathBuf,
    stop: Arc<AtomicBool>,
    origin_ns: Arc<AtomicU64>,
    tap: Option<JoinHandle<Result<TapReport, IpcError>>>,
    writer: Option<JoinHandle<Result<WriterReport, RecordError>>>,
}

/// Creates the file at `path` and starts recording the run `prefix`; returns once
/// every topic is subscribed (samples published from then on are recorded).
pub fn spawn(
    prefix: &str,
    path: &Path,
    cfg: &Config,
    opts: &RecorderOptions,
) -> Result<RecorderHandle, RecorderError> {
    spawn_to(prefix, Some(path), None, cfg, opts)
}

/// [`spawn`] into the file at `path` (with the 3D scene channels) and/or the live
/// view `live`: one tap, one writer deriving each message once for both.
pub fn spawn_to(
    prefix: &str,
    path: Option<&Path>,
    live: Option<LiveSink>,
    cfg: &Config,
    opts: &RecorderOptions,
) -> Result<RecorderHandle, RecorderError> {
    let mut derive = Derive::new(cfg)?;
    derive.scene_from_estimate = opts.scene_from_estimate;
    let rec = match path {
        Some(p) => Some(Recorder::create(p)?.with_scene(scene_geometry(cfg)?)?),
        None => None,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let origin_ns = Arc::new(AtomicU64::new(0));
    let (queue, samples) = offload::<Sample>(QUEUE_CAPACITY);
    let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
    let tap = {
        let (prefix, opts, stop) = (prefix.to_owned(), opts.clone(), stop.clone());
        std::thread::Builder::new()
            .name("recorder-tap".into())
            .spawn(move || tap_loop(&prefix, &opts, queue, &stop, ready_tx))
            .map_err(|e| RecorderError::Thread(e.to_string()))?
    };
    let ready = ready_rx
        .recv_timeout(READY_TIMEOUT)
        .unwrap_or_else(|_| Err("the tap thread did not subscribe in time".into()));
    if let Err(e) = ready {
        stop.store(true, Ordering::Release);
        // The tap's own error is the informative one.
        return Err(match tap.join() {
            Ok(Err(ipc)) => RecorderError::Ipc(ipc),
            _ => RecorderError::Thread(e),
        });
    }
    let writer = {
        let (origin_ns, prefix) = (origin_ns.clone(), prefix.to_owned());
        std::thread::Builder::new()
            .name("recorder-write".into())
            .spawn(move || write_loop((rec, live), samples, derive, &origin_ns, &prefix))
            .map_err(|e| RecorderError::Thread(e.to_string()))?
    };
    Ok(RecorderHandle {
        path: path.map(Path::to_path_buf).unwrap_or_default(),
        stop,
        origin_ns,
        tap: Some(tap),
        writer: Some(writer),
    })
}

impl RecorderHandle {
    /// The mission start (CLOCK_MONOTONIC ns): the recording's time origin.
    pub fn set_mission_start_ns(&self, t_ns: u64) {
        self.origin_ns.store(t_ns, Ordering::Release);
    }

    /// Takes what is still pending, writes the summary and closes the file. Call it
    /// after the processes stopped (the recording then holds their last samples).
    pub fn finish(mut self) -> Result<RecordStats, RecorderError> {
        self.stop.store(true, Ordering::Release);
        let tap = join(self.tap.take());
        let writer = join(self.writer.take());
        let (tap, writer) = (tap?, writer?);
        let topics: BTreeMap<String, TopicStats> = CHANNELS
            .iter()
            .zip(tap.topics)
            .map(|(c, s)| (c.to_string(), s))
            .collect();
        Ok(RecordStats {
            file_bytes: if self.path.as_os_str().is_empty() {
                0
            } else {
                std::fs::metadata(&self.path).map_or(0, |m| m.len())
            },
            path: std::mem::take(&mut self.path),
            missed: topics.values().map(|s| s.missed).sum(),
            topics,
            messages: writer.messages,
            wakes: tap.wakes,
            tap_cpu_s: tap.cpu_s,
            writer_cpu_s: writer.cpu_s,
            time_origin_ns: self.origin_ns.load(Ordering::Acquire),
        })
    }
}

fn join<T, E>(h: Option<JoinHandle<Result<T, E>>>) -> Result<T, RecorderError>
where
    RecorderError: From<E>,
{
    match h.map(JoinHandle::join) {
        Some(Ok(r)) => r.map_err(RecorderError::from),
        Some(Err(_)) => Err(RecorderError::Thread("panicked".into())),
        None => Err(RecorderError::Thread("already finished".into())),
    }
}

impl Drop for RecorderHandle {
    /// An unfinished recorder (the launcher failed) still stops its threads and
    /// closes a readable file.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.tap.take() {
            let _ = t.join();
        }
        if let Some(w) = self.writer.take() {
            let _ = w.join();
        }
    }
}

/// CPU time the calling thread has used, s (0 when /proc does not say).
fn thread_cpu_s() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(0.0, |ns| ns as f64 * 1e-9)
}

fn tap_loop(
    prefix: &str,
    opts: &RecorderOptions,
    queue: OffloadSender<Sample>,
    stop: &AtomicBool,
    ready: mpsc::Sender<Result<(), String>>,
) -> Result<TapReport, IpcError> {
    let rt = RtConfig {
        priority: opts.priority,
        ..RtConfig::default()
    }
    .apply();
    drop(rt);
    let setup = || -> Result<_, IpcError> {
        let ctx = Context::with_name(prefix, "recorder")?;
        let taps = (
            Tap::<MocapPose>::new(&ctx, topics::MOCAP.name(), Sample::Mocap)?,
            Tap::<ImuSample>::new(&ctx, topics::IMU.name(), Sample::Imu)?,
            Tap::<ImuSample>::new(&ctx, &opts.autopilot_imu_topic, Sample::AutopilotImu)?,
            Tap::<StateEstimate>::new(&ctx, topics::ESTIMATE.name(), Sample::Estimate)?,
            Tap::<MotorCommand>::new(&ctx, topics::MOTOR_COMMAND.name(), Sample::Command)?,
            Tap::<GroundTruth>::new(&ctx, topics::GROUND_TRUTH.name(), Sample::Truth)?,
            Tap::<LinkStatus>::new(&ctx, topics::LINK_STATUS.name(), Sample::Link)?,
            Tap::<ControllerStatus>::new(&ctx, topics::CONTROLLER_STATUS.name(), Sample::Status)?,
            Tap::<AutopilotText>::new(
                &ctx,
                topics::AUTOPILOT_STATUSTEXT.name(),
                Sample::AutopilotText,
            )?,
        );
        Ok((ctx, taps))
    };
    let (ctx, mut t) = match setup() {
        Ok(x) => x,
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return Err(e);
        }
    };
    let _ = ready.send(Ok(()));
    let mut wakes = 0u64;
    // Absolute deadlines, so the period does not drift by the pass's own time.
    let mut next = std::time::Instant::now();
    loop {
        // Checked before the sleep: after a stop, one more pass takes what is left.
        let stopping = stop.load(Ordering::Acquire);
        if !stopping {
            next += TAP_PERIOD;
            let now = std::time::Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                next = now;
            }
        }
        wakes += 1;
        t.0.take(&queue)?;
        t.1.take(&queue)?;
        t.2.take(&queue)?;
        t.3.take(&queue)?;
        t.4.take(&queue)?;
        t.5.take(&queue)?;
        t.6.take(&queue)?;
        t.7.take(&queue)?;
        t.8.take(&queue)?;
        if stopping {
            break;
        }
    }
    let topics = [
        t.0.finish(),
        t.1.finish(),
        t.2.finish(),
        t.3.finish(),
        t.4.finish(),
        t.5.finish(),
        t.6.finish(),
        t.7.finish(),
        t.8.finish(),
    ];
    drop(ctx);
    Ok(TapReport {
        topics,
        wakes,
        cpu_s: thread_cpu_s(),
    })
}

/// What the writer derives from the raw samples (the tether geometry of the run).
struct Derive {
    anchor_world_m: Vector3<f64>,
    world_from_anchor: Matrix3<f64>,
    length_m: f64,
    thrust_coeff: f64,
    /// [f_R, τ_x, τ_y, τ_z] from the four rotor thrusts.
    allocator: Allocator,
    metadata: Vec<(&'static str, String)>,
    last_phase: Option<u8>,
    /// The phase in effect at the mission start has been written after the origin.
    phase_at_origin: bool,
    estimated_tension_n: Option<f64>,
    /// The outer loop's nominal tension while it flies on the tether.
    nominal_tension_n: Option<f64>,
    /// The scene's vehicle pose from the estimate instead of the truth.
    scene_from_estimate: bool,
}

impl Derive {
    fn new(cfg: &Config) -> Result<Self, RecordError> {
        let a = cfg.analysis()?;
        // The keys of `SimRecorder` (the plot reads them), time_origin_ns at finish.
        let metadata = super::mcap::run_metadata(cfg, &a);
        Ok(Derive {
            anchor_world_m: a.anchor_world_m,
            world_from_anchor: a.frames.world_from_anchor,
            length_m: cfg.tether.length_m,
            thrust_coeff: cfg.vehicle.thrust_coeff,
            allocator: Allocator::new(&cfg.vehicle),
            metadata,
            last_phase: None,
            phase_at_origin: false,
            estimated_tension_n: None,
            nominal_tension_n: None,
            scene_from_estimate: false,
        })
    }

    /// Writes one sample, its derived channels and its part of the 3D scene.
    fn write(
        &mut self,
        rec: &mut impl Sink,
        sample: &Sample,
        origin_ns: u64,
    ) -> Result<(), RecordError> {
        match sample {
            Sample::Mocap(m) => rec.record(m.header.sample_time_ns, m)?,
            Sample::Imu(m) => rec.record(m.header.sample_time_ns, m)?,
            Sample::AutopilotImu(m) => rec.put(CHANNELS[2], m.header.sample_time_ns, m)?,
            Sample::Link(m) => rec.record(m.header.sample_time_ns, m)?,
            Sample::AutopilotText(m) => rec.put(CHANNELS[8], m.header.sample_time_ns, m)?,
            Sample::Status(m) => {
                let t = m.header.sample_time_ns;
                rec.record(t, m)?;
                // The scene's reference trail and phase log.
                rec.status(t, m)?;
                let tethered = m.tethered != 0;
                self.nominal_tension_n = tethered.then_some(m.nominal_tension_n);
                // The tethered controller's flat reference (in free flight the
                // controller tracks a position path, not y_d).
                if tethered {
                    rec.record(
                        t,
                        &ReferenceSample {
                            header: m.header,
                            q_rad: m.q_rad,
                            q_dot_radps: m.q_dot_radps,
                            q_ddot_radps2: m.q_ddot_radps2,
                            theta_a_rad: m.theta_a_rad,
                            yaw_rad: m.yaw_rad,
                            rate_body_radps: [0.0; 3],
                        },
                    )?;
                }
            }
            Sample::Estimate(m) => {
                rec.record(m.header.sample_time_ns, m)?;
                if self.scene_from_estimate {
                    rec.vehicle(m.header.sample_time_ns, &VehiclePose::from(m))?;
                }
                self.estimated_tension_n = Some(m.tension_n);
            }
            Sample::Truth(m) => {
                let t = m.header.sample_time_ns;
                rec.record(t, m)?;
                rec.vehicle(t, &VehiclePose::from(m))?;
                let [w, i, j, k] = m.quat_world_from_body;
                let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, i, j, k));
                let flat = FlatState::of(
                    m.header,
                    &Vector3::from(m.pos_world_m),
                    &Vector3::from(m.vel_world_mps),
                    q.to_rotation_matrix().matrix(),
                    &self.anchor_world_m,
                    &self.world_from_anchor,
                    self.length_m,
                );
                rec.record(t, &flat)?;
                // The estimate held since it arrived (the estimator runs at the IMU
                // rate, the truth at the sim's tick rate).
                let tether = TetherSample {
                    header: m.header,
                    true_n: m.tension_n,
                    nominal_n: self.nominal_tension_n,
                    estimated_n: self.estimated_tension_n,
                };
                rec.record(t, &tether)?;
            }
            Sample::Command(m) => {
                let t = m.header.sample_time_ns;
                rec.record(t, m)?;
                let armed = m.armed != 0;
                let f = m.rotor_speed_radps.map(|w| {
                    if armed {
                        self.thrust_coeff * w * w
                    } else {
                        0.0
                    }
                });
                // The wrench of the commanded rotor speeds (the controller's own
                // thrust and torque are not on shared memory).
                let wrench = self.allocator.wrench_from_thrusts * Vector4::from(f);
                let control = ControlSample {
                    header: m.header,
                    armed,
                    thrust_n: wrench[0],
                    torque_body_nm: [wrench[1], wrench[2], wrench[3]],
                    rotor_force_n: f,
                };
                rec.record(t, &control)?;
                let at_origin = !self.phase_at_origin && origin_ns > 0 && t >= origin_ns;
                if self.last_phase != Some(m.phase) || at_origin {
                    self.phase_at_origin |= at_origin;
                    self.last_phase = Some(m.phase);
                    if let Some(p) = Phase::from_index(m.phase) {
                        let change = PhaseChange {
                            header: m.header,
                            name: p.name(),
                            index: m.phase,
                        };
                        rec.record(t, &change)?;
                    }
                }
            }
        }
        Ok(())
    }
}

fn write_loop(
    mut out: (Option<Recorder<BufWriter<File>>>, Option<LiveSink>),
    samples: OffloadReceiver<Sample>,
    mut derive: Derive,
    origin_ns: &AtomicU64,
    prefix: &str,
) -> Result<WriterReport, RecordError> {
    let mut samples_in = 0u64;
    loop {
        match samples.recv_timeout(Duration::from_millis(100)) {
            Ok(s) => {
                samples_in += 1;
                derive.write(&mut out, &s, origin_ns.load(Ordering::Acquire))?;
            }
            Err(Recv::Timeout) => {}
            // The tap has stopped and everything it queued is written.
            Err(Recv::Closed) => break,
        }
    }
    let mut meta = std::mem::take(&mut derive.metadata);
    meta.push((
        "time_origin_ns",
        origin_ns.load(Ordering::Acquire).to_string(),
    ));
    meta.push(("source", "incline up (shared memory)".to_string()));
    meta.push(("prefix", prefix.to_string()));
    let entries: Vec<(&str, String)> = meta.iter().map(|(k, v)| (*k, v.clone())).collect();
    out.metadata(METADATA_NAME, &entries)?;
    // Without a file: the samples handed to the live view.
    let messages = out.0.as_ref().map_or(samples_in, Recorder::messages);
    out.close()?;
    Ok(WriterReport {
        messages,
        cpu_s: thread_cpu_s(),
    })
}
