//! The sim process without its ports: the plant, its sensors and the referee on the
//! simulated clock mapped onto CLOCK_MONOTONIC (`t_mono = origin + t_sim`); times
//! and commands in, sensor messages, ground truth and phase events out.

use incline_controller::{Phase, Scenario, VehicleState};
use incline_runtime::msg::{
    GroundTruth, Header, ImuSample, MocapPose, MotorCommand, StateEstimate,
};
use incline_sim::sensors::{SensorTruth, Sensors};
use incline_sim::{Plant, RotorSegment};
use nalgebra::Vector3;

use super::COMMAND_TIMEOUT;
use crate::config::Config;
use crate::nodes::lifecycle::warmup_steps;
use crate::referee::{ErrorSums, Referee};
use crate::world::{true_state, World};

/// Truths kept for matching estimates to their sample time (IMU samples).
const TRUTH_RING: usize = 32;

/// What one physics step released.
#[derive(Clone, Copy, Debug)]
pub enum SimOutput {
    Mocap(MocapPose),
    Imu(ImuSample),
    /// The commanded phase changed at this mission time, s.
    Phase(Phase, f64),
    /// The scenario reached its end condition at this mission time, s.
    Done(f64),
    /// The plant's true state at a ground-truth instant ([`SimLogic::publish_truth_every`]).
    Truth(GroundTruth),
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Active {
    rotor_speed_radps: [f64; 4],
    armed: bool,
}

/// Command switches kept inside one physics step (more arriving in one step replace
/// the last one: a 2 kHz step sees at most one 500 Hz command in normal operation).
const MAX_SWITCHES: usize = 3;

/// Failsafe counters of the command paths.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FailsafeCounters {
    pub ticks: u64,
    pub events: u64,
}

/// See the module doc.
pub struct SimLogic {
    dt_s: f64,
    warmup: u64,
    origin_ns: u64,
    k: u64,
    plant: Plant,
    sensors: Sensors,
    referee: Referee,
    /// What the sensors see during the warm-up: the vehicle held still.
    held: SensorTruth,
    /// The command at the start of the next physics step.
    active: Active,
    /// The commanded phase the referee follows.
    phase: Phase,
    /// Commands that arrived inside the next physics step: (fraction of the step, command).
    switches: [(f64, Active); MAX_SWITCHES],
    n_switches: usize,
    had_command: bool,
    in_failsafe: bool,
    truths: [(u64, VehicleState, f64); TRUTH_RING],
    truth_next: usize,
    errors: ErrorSums,
    failsafe: FailsafeCounters,
    done: bool,
    /// Physics steps between ground-truth outputs (0: none).
    truth_every: u64,
}

impl SimLogic {
    /// The true plant of `World::new(cfg, scenario)`, its sensors and referee.
    pub fn new(cfg: &Config, scenario: Scenario) -> Result<SimLogic, crate::world::WorldError> {
        let world = World::new(cfg, scenario)?;
        let s0 = world.plant.state;
        Ok(SimLogic {
            dt_s: cfg.sim.physics.dt_s,
            warmup: warmup_steps(cfg),
            origin_ns: 0,
            k: 0,
            held: SensorTruth {
                pos_world_m: s0.pos_world_m,
                world_from_body: s0.world_from_body,
                rate_body_radps: Vector3::zeros(),
                accel_world_mps2: Vector3::zeros(),
            },
            active: Active {
                rotor_speed_radps: s0.rotor_speed_radps,
                armed: scenario.starts_flying(),
            },
            phase: scenario.initial_phase(),
            switches: [(
                0.0,
                Active {
                    rotor_speed_radps: [0.0; 4],
                    armed: false,
                },
            ); MAX_SWITCHES],
            n_switches: 0,
            truths: [(0, true_state(&world.plant, 0.0), 0.0); TRUTH_RING],
            referee: Referee::new(cfg, &world),
            plant: world.plant,
            sensors: Sensors::new(&cfg.sim.sensors, cfg.sim.seed),
            had_command: false,
            in_failsafe: false,
            truth_next: 0,
            errors: ErrorSums::default(),
            failsafe: FailsafeCounters::default(),
            done: false,
            truth_every: 0,
        })
    }

    /// The run's start (CLOCK_MONOTONIC ns): simulated time 0.
    pub fn set_origin_ns(&mut self, origin_ns: u64) {
        self.origin_ns = origin_ns;
    }

    /// Releases the ground truth every `period_ns` of simulated time (a multiple of
    /// the physics step) as [`SimOutput::Truth`], from inside [`advance_to`]: a tick
    /// that wakes late and steps the plant over several periods still releases every
    /// one of them, so the truth stream has no gaps where the process was late.
    ///
    /// [`advance_to`]: Self::advance_to
    pub fn publish_truth_every(&mut self, period_ns: u64) {
        let dt_ns = (self.dt_s * 1e9).round() as u64;
        self.truth_every = period_ns.checked_div(dt_ns).unwrap_or(0);
    }

    /// Takes the physics steps up to `deadline_ns` under the current command; `out`
    /// sees every sensor message (stamped on the monotonic clock) and phase event.
    pub fn advance_to(&mut self, deadline_ns: u64, out: &mut impl FnMut(SimOutput)) {
        let elapsed_ns = deadline_ns.saturating_sub(self.origin_ns);
        let target = (elapsed_ns as f64 / (self.dt_s * 1e9) + 1e-6).floor() as u64;
        while self.k < target && !self.done {
            self.k += 1;
            self.step_once(out);
        }
    }

    fn sample_ns(&self, k: u64) -> u64 {
        self.origin_ns + (k as f64 * self.dt_s * 1e9).round() as u64
    }

    /// The mission's start on the monotonic clock (the end of the warm-up), ns.
    pub fn mission_start_ns(&self) -> u64 {
        self.sample_ns(self.warmup)
    }

    /// Still holding the vehicle still for the estimator warm-up.
    pub fn in_warmup(&self) -> bool {
        self.k <= self.warmup
    }

    fn step_once(&mut self, out: &mut impl FnMut(SimOutput)) {
        let t_sim_ns = (self.k as f64 * self.dt_s * 1e9).round() as u64;
        let sensed = if self.in_warmup() {
            self.sensors.update(t_sim_ns, &self.held)
        } else {
            let a = self.active;
            if self.n_switches == 0 {
                self.plant.step(&a.rotor_speed_radps, a.armed);
            } else {
                self.step_with_switches();
            }
            let t_s = (self.k - self.warmup) as f64 * self.dt_s;
            if let Some(p) = self.referee.on_step(t_s, self.phase, &self.plant) {
                out(SimOutput::Phase(p, t_s));
            }
            if self.referee.done() {
                self.done = true;
                out(SimOutput::Done(t_s));
            }
            let s = self.plant.state;
            let f = *self.plant.forces();
            let truth = SensorTruth {
                pos_world_m: s.pos_world_m,
                world_from_body: s.world_from_body,
                rate_body_radps: s.rate_body_radps,
                accel_world_mps2: f.accel_world_mps2,
            };
            self.sensors.update(t_sim_ns, &truth)
        };
        if let Some(mut m) = sensed.mocap {
            m.header.sample_time_ns += self.origin_ns;
            out(SimOutput::Mocap(m));
        }
        if let Some(mut imu) = sensed.imu {
            imu.header.sample_time_ns += self.origin_ns;
            if !self.in_warmup() {
                let t_s = (self.k - self.warmup) as f64 * self.dt_s;
                self.truths[self.truth_next] = (
                    imu.header.sample_time_ns,
                    true_state(&self.plant, t_s),
                    self.plant.forces().tension_n,
                );
                self.truth_next = (self.truth_next + 1) % TRUTH_RING;
            }
            out(SimOutput::Imu(imu));
        }
        if self.truth_every > 0 && self.k % self.truth_every == 0 {
            out(SimOutput::Truth(self.ground_truth()));
        }
    }

    /// The physics step with the commands that arrived inside it, each from its
    /// instant (docs/design.md §5); the last one is in force afterwards.
    fn step_with_switches(&mut self) {
        let seg = |a: &Active, fraction: f64| RotorSegment {
            rotor_cmd_radps: a.rotor_speed_radps,
            armed: a.armed,
            fraction,
        };
        let mut segs = [seg(&self.active, 0.0); MAX_SWITCHES + 1];
        let (mut from, mut prev) = (0.0, self.active);
        for (i, (at, a)) in self.switches[..self.n_switches].iter().enumerate() {
            segs[i] = seg(&prev, at - from);
            (from, prev) = (*at, *a);
        }
        segs[self.n_switches] = seg(&prev, 1.0 - from);
        self.plant.step_segments(&segs[..=self.n_switches]);
        self.active = prev;
        self.n_switches = 0;
    }

    /// The command in force from `at_ns` on: inside the next physics step it becomes
    /// a switch at that instant, at or before its start it replaces the command.
    fn apply_at(&mut self, a: Active, at_ns: u64) {
        let start_ns = self.sample_ns(self.k);
        let frac = at_ns.saturating_sub(start_ns) as f64 / (self.dt_s * 1e9);
        if a == self.current() {
            return;
        }
        if frac <= 0.0 {
            self.active = a;
            self.n_switches = 0;
        } else if self.n_switches == MAX_SWITCHES {
            self.switches[MAX_SWITCHES - 1].1 = a;
        } else {
            // Normally frac < 1 (the caller advanced the plant to `at_ns` first).
            self.switches[self.n_switches] = (frac.min(1.0), a);
            self.n_switches += 1;
        }
    }

    /// The command in force now (the last switch inside the step, if any).
    fn current(&self) -> Active {
        match self.n_switches {
            0 => self.active,
            n => self.switches[n - 1].1,
        }
    }

    /// The plant's true state now, stamped with the current physics step's time.
    pub fn ground_truth(&self) -> GroundTruth {
        let s = self.plant.state;
        let f = *self.plant.forces();
        let q = s.world_from_body.quaternion();
        GroundTruth {
            header: Header {
                sample_time_ns: self.sample_ns(self.k),
                ..Default::default()
            },
            pos_world_m: s.pos_world_m.into(),
            vel_world_mps: s.vel_world_mps.into(),
            quat_world_from_body: [q.w, q.i, q.j, q.k],
            rate_body_radps: s.rate_body_radps.into(),
            rotor_speed_radps: s.rotor_speed_radps,
            tension_n: f.tension_n,
            normal_force_n: f.normal_force_n,
            contacts: f.contacts,
            _pad: [0; 7],
        }
    }

    /// The IMU of the vehicle at rest in its current attitude (specific force
    /// `Rᵀ g z_W`, no rotation, no noise), stamped `t_ns`: what the autopilot reads
    /// before the run starts and after it ended. Never published on shared memory.
    pub fn at_rest_imu(&self, t_ns: u64) -> ImuSample {
        let r = self.plant.state.world_from_body;
        let f = r.inverse() * Vector3::new(0.0, 0.0, incline_runtime::model::GRAVITY_MPS2);
        ImuSample {
            header: Header {
                sample_time_ns: t_ns,
                ..Default::default()
            },
            gyro_body_radps: [0.0; 3],
            accel_body_mps2: f.into(),
        }
    }

    /// The shared-memory path at `now_ns` (a tick's deadline, or a command's arrival
    /// after [`Self::advance_to`] that instant): the newest fresh command (`None`:
    /// none fresh) is held from `now_ns` on; none since the mission start for
    /// [`COMMAND_TIMEOUT`], or none after one: rotors stopped (failsafe counted).
    pub fn on_shm_command(&mut self, latest: Option<&MotorCommand>, now_ns: u64) {
        if self.in_warmup() {
            return;
        }
        match latest {
            Some(c) => {
                self.phase = Phase::from_index(c.phase).unwrap_or(self.phase);
                let a = Active {
                    rotor_speed_radps: c.rotor_speed_radps,
                    armed: c.armed != 0,
                };
                self.apply_at(a, now_ns);
                self.had_command = true;
                self.in_failsafe = false;
            }
            None => {
                let waited_ns = now_ns.saturating_sub(self.sample_ns(self.warmup));
                if self.had_command || waited_ns > COMMAND_TIMEOUT.as_nanos() as u64 {
                    if !self.in_failsafe {
                        self.failsafe.events += 1;
                        self.in_failsafe = true;
                    }
                    self.failsafe.ticks += 1;
                    let stop = Active {
                        rotor_speed_radps: [0.0; 4],
                        armed: false,
                    };
                    self.apply_at(stop, now_ns);
                }
            }
        }
    }

    /// The MAVLink path at a tick (`now_ns`): the stand-in's rotor speeds (`None`:
    /// disarmed) and whether its failsafe is engaged; `phase_from` (the controller's
    /// newest command) gives only the phase the referee follows.
    pub fn on_autopilot(
        &mut self,
        rotor_speed_radps: Option<[f64; 4]>,
        failsafe: bool,
        phase_from: Option<&MotorCommand>,
        now_ns: u64,
    ) {
        if self.in_warmup() {
            return;
        }
        if let Some(c) = phase_from {
            self.phase = Phase::from_index(c.phase).unwrap_or(self.phase);
        }
        if failsafe {
            self.failsafe.ticks += 1;
            if !self.in_failsafe {
                self.failsafe.events += 1;
            }
        }
        self.in_failsafe = failsafe;
        self.on_autopilot_setpoint(rotor_speed_radps, now_ns);
    }

    /// The stand-in's rotor speeds (`None`: disarmed) in force from `now_ns` on: a
    /// setpoint applied on its arrival, after [`Self::advance_to`] that instant
    /// (docs/design.md §5).
    pub fn on_autopilot_setpoint(&mut self, rotor_speed_radps: Option<[f64; 4]>, now_ns: u64) {
        if self.in_warmup() {
            return;
        }
        let a = match rotor_speed_radps {
            Some(w) => {
                self.had_command = true;
                Active {
                    rotor_speed_radps: w,
                    armed: true,
                }
            }
            None => Active {
                rotor_speed_radps: [0.0; 4],
                armed: false,
            },
        };
        self.apply_at(a, now_ns);
    }

    /// Compares a state estimate with the truth at its sample time (tethered flight
    /// only).
    pub fn on_estimate(&mut self, e: &StateEstimate) {
        if self.in_warmup() || !self.referee.flying_tethered() {
            return;
        }
        let sample = e.header.sample_time_ns;
        if let Some((_, truth, tension)) = self.truths.iter().find(|t| t.0 == sample) {
            self.errors.add(e, truth, *tension);
        }
    }

    pub fn done(&self) -> bool {
        self.done
    }

    pub fn physics_steps(&self) -> u64 {
        self.k
    }

    pub fn failsafe(&self) -> FailsafeCounters {
        self.failsafe
    }

    pub fn outcome(&self) -> crate::nodes::summary::Outcome {
        self.referee.outcome(&self.plant)
    }

    pub fn estimator_errors(&self) -> crate::nodes::summary::EstimatorErrors {
        self.errors.summary()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ORIGIN_NS: u64 = 5_000_000_000;

    fn sim() -> (SimLogic, Config) {
        let cfg = Config::default();
        let mut s = SimLogic::new(&cfg, Scenario::Landing).unwrap();
        s.set_origin_ns(ORIGIN_NS);
        (s, cfg)
    }

    #[test]
    fn sensors_release_at_their_rates_on_the_monotonic_clock() {
        let (mut s, _) = sim();
        let (mut imu, mut mocap, mut last_imu_ns) = (0, 0, 0);
        s.advance_to(ORIGIN_NS + 1_000_000_000, &mut |o| match o {
            SimOutput::Imu(m) => {
                imu += 1;
                assert!(m.header.sample_time_ns > last_imu_ns);
                last_imu_ns = m.header.sample_time_ns;
            }
            SimOutput::Mocap(_) => mocap += 1,
            _ => {}
        });
        assert!((495..=505).contains(&imu), "{imu} IMU samples in 1 s");
        assert!((115..=125).contains(&mocap), "{mocap} mocap frames in 1 s");
        assert!(last_imu_ns > ORIGIN_NS + 990_000_000 && last_imu_ns <= ORIGIN_NS + 1_000_000_000);
        assert_eq!(
            s.ground_truth().header.sample_time_ns,
            ORIGIN_NS + 1_000_000_000
        );
    }

    #[test]
    fn a_late_advance_over_many_ticks_releases_every_ground_truth_instant() {
        let (mut s, _) = sim();
        s.publish_truth_every(1_000_000);
        let mut stamps = Vec::new();
        // One on-time tick, then a wake-up 7 ms late (what a stalled process sees).
        for to in [ORIGIN_NS + 1_000_000, ORIGIN_NS + 8_000_000] {
            s.advance_to(to, &mut |o| {
                if let SimOutput::Truth(t) = o {
                    stamps.push(t.header.sample_time_ns);
                }
            });
        }
        let want: Vec<u64> = (1..=8).map(|i| ORIGIN_NS + i * 1_000_000).collect();
        assert_eq!(stamps, want);
    }

    #[test]
    fn a_command_applies_from_its_arrival_instant_inside_the_physics_step() {
        let (mut s, cfg) = sim();
        let dt_ns = (cfg.sim.physics.dt_s * 1e9).round() as u64;
        let tau = s.plant.params().vehicle.motor_time_constant_s;
        let warmup_end = ORIGIN_NS + (cfg.sim.estimator_warmup_s * 1e9) as u64;
        let t0 = warmup_end + 10 * dt_ns;
        s.advance_to(t0, &mut |_| {});
        let hover = s.ground_truth().rotor_speed_radps[0];
        let cmd = |w: f64| MotorCommand {
            rotor_speed_radps: [w; 4],
            armed: 1,
            phase: Phase::Hover as u8,
            ..Default::default()
        };
        let (c0, c1) = (hover - 40.0, hover + 60.0);
        // c0 from the step boundary t0, c1 from 40 % into the next step.
        s.on_shm_command(Some(&cmd(c0)), t0);
        let w0 = s.ground_truth().rotor_speed_radps[0];
        let arrival = t0 + dt_ns * 2 / 5;
        s.advance_to(arrival, &mut |_| {});
        assert_eq!(s.physics_steps(), (t0 - ORIGIN_NS) / dt_ns, "no step yet");
        s.on_shm_command(Some(&cmd(c1)), arrival);
        s.advance_to(t0 + dt_ns, &mut |_| {});
        let lag = |w: f64, c: f64, f: f64| c + (w - c) * (-f * cfg.sim.physics.dt_s / tau).exp();
        let want = lag(lag(w0, c0, 0.4), c1, 0.6);
        let got = s.ground_truth().rotor_speed_radps[0];
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        // The next step is under c1 alone.
        s.advance_to(t0 + 2 * dt_ns, &mut |_| {});
        let got2 = s.ground_truth().rotor_speed_radps[0];
        assert!((got2 - lag(want, c1, 1.0)).abs() < 1e-9);
    }

    #[test]
    fn at_rest_the_imu_reads_gravity_in_the_body_frame() {
        let (s, _) = sim();
        let imu = s.at_rest_imu(7);
        assert_eq!(imu.header.sample_time_ns, 7);
        let f = Vector3::from(imu.accel_body_mps2);
        assert!((f.norm() - incline_runtime::model::GRAVITY_MPS2).abs() < 1e-9);
        // In the world frame it points straight up, whatever the attitude.
        let up_world = s.plant.state.world_from_body * f;
        assert!((up_world.normalize() - Vector3::z()).norm() < 1e-9);
    }

    #[test]
    fn without_commands_after_the_warmup_the_rotors_stop_and_it_is_counted() {
        let (mut s, cfg) = sim();
        let warmup_end = ORIGIN_NS + (cfg.sim.estimator_warmup_s * 1e9) as u64;
        s.advance_to(warmup_end, &mut |_| {});
        let hover = s.ground_truth().rotor_speed_radps;
        s.on_shm_command(None, warmup_end);
        assert_eq!(
            s.failsafe(),
            FailsafeCounters::default(),
            "warm-up: no failsafe"
        );
        let tick_ns = 1_000_000;
        let mut t = warmup_end;
        while t < warmup_end + 60_000_000 {
            t += tick_ns;
            s.advance_to(t, &mut |_| {});
            s.on_shm_command(None, t);
        }
        let f = s.failsafe();
        assert_eq!(f.events, 1);
        assert!(f.ticks >= 9 && f.ticks <= 11, "{f:?}");
        let w = s.ground_truth().rotor_speed_radps;
        assert!(
            w.iter().zip(&hover).all(|(w, h)| w < h),
            "{w:?} vs {hover:?}"
        );
    }

    #[test]
    fn a_fresh_command_ends_the_failsafe_and_drives_the_plant() {
        let (mut s, cfg) = sim();
        let warmup_end = ORIGIN_NS + (cfg.sim.estimator_warmup_s * 1e9) as u64;
        s.advance_to(warmup_end + 100_000_000, &mut |_| {});
        s.on_shm_command(None, warmup_end + 100_000_000);
        assert_eq!(s.failsafe().events, 1);
        let w = s.ground_truth().rotor_speed_radps;
        let target = w.map(|x| 0.9 * x);
        let cmd = MotorCommand {
            rotor_speed_radps: target,
            armed: 1,
            phase: Phase::Hover as u8,
            ..Default::default()
        };
        s.on_shm_command(Some(&cmd), warmup_end + 101_000_000);
        s.advance_to(warmup_end + 300_000_000, &mut |_| {});
        let w2 = s.ground_truth().rotor_speed_radps;
        for i in 0..4 {
            assert!(
                (w2[i] - target[i]).abs() < 0.5 * (w[i] - target[i]).abs(),
                "{w2:?}"
            );
        }
        s.on_shm_command(None, warmup_end + 300_000_000);
        assert_eq!(
            s.failsafe().events,
            2,
            "stale after a command: failsafe again"
        );
    }
}
