//! The sim recorder: turns each control step of `incline sim` ([`StepRecord`]) into
//! the wire types the processes of `incline up` exchange plus the sim-side views
//! and the 3D scene, and hands them to a [`Sink`] (a [`Recorder`](super::Recorder),
//! the live view, or both); optionally paced to wall time (`--live`).

use crate::closed_loop::StepRecord;
use crate::config::Config;
use incline_controller::Phase;
use incline_live::VehiclePose;
use incline_runtime::msg::{ControllerStatus, GroundTruth, Header, MotorCommand};
use nalgebra::{Matrix3, Vector3};
use std::time::{Duration, Instant};

use super::mcap::{run_metadata, RecordError, METADATA_NAME};
use super::schema::*;
use super::sink::Sink;

/// Adapts the in-process closed loop's [`StepRecord`]s to recorder messages.
///
/// Per 500 Hz step: /truth, /truth/flat, /motor_command, /control, /tether, /timing,
/// /estimate (when the estimator runs), /reference (while armed); /mocap and /imu as
/// the sensors release them; /phase on change; the scene from the truth and a
/// controller status built from the step's output.
pub struct SimRecorder<S: Sink> {
    rec: S,
    thrust_coeff: f64,
    anchor_world_m: Vector3<f64>,
    world_from_anchor: Matrix3<f64>,
    length_m: f64,
    period_us: f64,
    last_phase: Option<Phase>,
    seq: u64,
    last_step_end: Option<Instant>,
    error: Option<RecordError>,
    /// Real-time pacing: the wall time and simulated time of the first step.
    pace: Option<Option<(Instant, f64)>>,
}

impl<S: Sink> std::fmt::Debug for SimRecorder<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimRecorder")
            .field("seq", &self.seq)
            .field("real_time", &self.pace.is_some())
            .finish_non_exhaustive()
    }
}

impl<S: Sink> SimRecorder<S> {
    /// A recorder for a run of `cfg`; writes the parameters as MCAP metadata.
    pub fn new(mut rec: S, cfg: &Config) -> Result<Self, RecordError> {
        let a = cfg.analysis()?;
        let mut meta = run_metadata(cfg, &a);
        // Timestamps are simulated ns from the start of the run.
        meta.push(("time_origin_ns", "0".to_string()));
        rec.metadata(METADATA_NAME, &meta)?;
        Ok(SimRecorder {
            rec,
            thrust_coeff: cfg.vehicle.thrust_coeff,
            anchor_world_m: a.anchor_world_m,
            world_from_anchor: a.frames.world_from_anchor,
            length_m: cfg.tether.length_m,
            period_us: cfg.sim.control_period_s * 1e6,
            last_phase: None,
            seq: 0,
            last_step_end: None,
            error: None,
            pace: None,
        })
    }

    /// Paces the run to wall time: after each step it sleeps until the wall clock
    /// has caught up with the simulated clock (the sleep is not in `/timing`).
    pub fn real_time(mut self) -> Self {
        self.pace = Some(None);
        self
    }

    fn wait_for_wall_time(&mut self, t_s: f64) {
        let Some(pace) = &mut self.pace else { return };
        let (wall0, t0) = *pace.get_or_insert((Instant::now(), t_s));
        let due = wall0 + Duration::from_secs_f64((t_s - t0 + self.period_us * 1e-6).max(0.0));
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }

    /// Records one control step; the first error is kept for [`finish`](Self::finish)
    /// and stops further writing.
    pub fn observe(&mut self, r: &StepRecord) {
        let started = Instant::now();
        if self.error.is_none() {
            if let Err(e) = self.write_step(r, started) {
                self.error = Some(e);
            }
        }
        self.wait_for_wall_time(r.t_s);
        self.last_step_end = Some(Instant::now());
    }

    fn write_step(&mut self, r: &StepRecord, started: Instant) -> Result<(), RecordError> {
        let t_ns = (r.t_s * 1e9).round() as u64;
        self.seq += 1;
        let header = Header {
            sample_time_ns: t_ns,
            publish_time_ns: t_ns,
            seq: self.seq,
        };
        let s = &r.plant.state;
        // Forces at the recorded state (pure; the plant's cached forces are those of
        // its last substep, and all zero before the first one).
        let (f, _) = r.plant.evaluate(s);
        let f = &f;
        let q = s.world_from_body;
        let rot = *q.to_rotation_matrix().matrix();
        let out = r.output;

        if let Some(m) = r.mocap {
            self.rec.record(m.header.publish_time_ns, m)?;
        }
        if let Some(m) = r.imu {
            self.rec.record(m.header.publish_time_ns, m)?;
        }
        if self.last_phase != Some(out.phase) {
            self.last_phase = Some(out.phase);
            let p = PhaseChange {
                header,
                name: out.phase.name(),
                index: out.phase as u8,
            };
            self.rec.record(t_ns, &p)?;
        }
        let truth = GroundTruth {
            header,
            pos_world_m: s.pos_world_m.into(),
            vel_world_mps: s.vel_world_mps.into(),
            quat_world_from_body: [q.w, q.i, q.j, q.k],
            rate_body_radps: s.rate_body_radps.into(),
            rotor_speed_radps: s.rotor_speed_radps,
            tension_n: f.tension_n,
            normal_force_n: f.normal_force_n,
            contacts: f.contacts,
            _pad: [0; 7],
        };
        self.rec.record(t_ns, &truth)?;
        self.rec.vehicle(t_ns, &VehiclePose::from(&truth))?;
        let flat = FlatState::of(
            header,
            &s.pos_world_m,
            &s.vel_world_mps,
            &rot,
            &self.anchor_world_m,
            &self.world_from_anchor,
            self.length_m,
        );
        self.rec.record(t_ns, &flat)?;
        if let Some(e) = r.estimate {
            self.rec.record(t_ns, e)?;
        }
        // The command derives from the state's sensor sample (the estimate's IMU sample).
        let cmd = MotorCommand {
            header: Header {
                sample_time_ns: r.estimate.map_or(t_ns, |e| e.header.sample_time_ns),
                ..header
            },
            rotor_speed_radps: out.rotor_speed_radps,
            armed: out.armed as u8,
            phase: out.phase as u8,
            hold: 0,
            _pad: [0; 5],
        };
        self.rec.record(t_ns, &cmd)?;
        let control = ControlSample {
            header,
            armed: out.armed,
            thrust_n: out.thrust_n,
            torque_body_nm: out.torque_body_nm.into(),
            rotor_force_n: out.rotor_speed_radps.map(|w| {
                if out.armed {
                    self.thrust_coeff * w * w
                } else {
                    0.0
                }
            }),
        };
        self.rec.record(t_ns, &control)?;
        let tethered_reference = out.armed && out.nominal_tension_n > 0.0;
        // What the controller of `incline up` publishes as its status.
        let rf = &out.reference;
        let status = ControllerStatus {
            header,
            q_rad: rf.q.into(),
            q_dot_radps: rf.q_dot.into(),
            q_ddot_radps2: rf.q_ddot.into(),
            theta_a_rad: rf.theta_a_rad,
            yaw_rad: rf.yaw_rad,
            thrust_n: out.thrust_n,
            nominal_tension_n: out.nominal_tension_n,
            phase: out.phase as u8,
            tethered: tethered_reference as u8,
            _pad: [0; 6],
        };
        self.rec.status(t_ns, &status)?;
        if out.armed {
            let rf = &out.reference;
            let reference = ReferenceSample {
                header,
                q_rad: rf.q.into(),
                q_dot_radps: rf.q_dot.into(),
                q_ddot_radps2: rf.q_ddot.into(),
                theta_a_rad: rf.theta_a_rad,
                yaw_rad: rf.yaw_rad,
                rate_body_radps: rf.rate_body_radps.into(),
            };
            self.rec.record(t_ns, &reference)?;
        }
        let tether = TetherSample {
            header,
            true_n: f.tension_n,
            nominal_n: tethered_reference.then_some(out.nominal_tension_n),
            estimated_n: r.estimate.map(|e| e.tension_n),
        };
        self.rec.record(t_ns, &tether)?;
        if let Some(end) = self.last_step_end {
            let timing = StepTiming {
                header,
                step_wall_us: started.duration_since(end).as_secs_f64() * 1e6,
                period_us: self.period_us,
            };
            self.rec.record(t_ns, &timing)?;
        }
        Ok(())
    }

    /// Closes the sink (finishes the file); reports the first error met while
    /// recording.
    pub fn finish(self) -> Result<(), RecordError> {
        if let Some(e) = self.error {
            return Err(e);
        }
        self.rec.close()
    }
}
