//! The emulator without its sockets: the true plant of [`World`], its sensors and
//! the referee, on a simulated clock mapped onto CLOCK_MONOTONIC
//! (`t_mono = origin + t_sim`). Unlike `SimLogic` (docs/design.md §5), nobody tells
//! it when the mission starts: the vehicle is held still (the autopilot's own
//! position hold, the sensors reading the vehicle at rest) until the autopilot is
//! armed in OFFBOARD ([`EmulatorLogic::release`]); from then on the plant flies on
//! the autopilot's rotor speeds. The referee follows a phase inferred from what the
//! wire shows (rotors spinning or stopped) and the plant's own contact with the
//! slope, see [`inferred_phase`] (docs/design.md §5: a real vehicle sends no phase).
//! The flight judged ends when the companion stops commanding it
//! ([`EmulatorLogic::companion_stopped`]): the figures are the plant's at the last
//! setpoint, not after the autopilot's failsafe took over.

use incline_controller::{Phase, Scenario};
use incline_runtime::msg::{Header, ImuSample, MocapPose};
use incline_sim::sensors::{SensorTruth, Sensors};
use incline_sim::Plant;
use nalgebra::Vector3;

use crate::config::Config;
use crate::nodes::summary::Outcome;
use crate::referee::Referee;
use crate::world::World;

/// What one physics step released.
#[derive(Clone, Copy, Debug)]
pub enum EmulatorOutput {
    /// A mocap frame released now (its `sample_time_ns` is the capture instant).
    Mocap(MocapPose),
    /// A frame the mocap did not deliver (an `emulate.mocap_dropouts_s` window).
    MocapDropped(MocapPose),
    Imu(ImuSample),
    /// The inferred phase changed at this mission time, s.
    Phase(Phase, f64),
    /// The referee's end condition at this mission time, s.
    Done(f64),
}

/// The phase the referee follows, from the wire and the plant alone (the emulator
/// cannot see the controller's phase). `spins`: the rotors' spinning episodes begun
/// so far; `lifted`: in this episode the vehicle has left the slope after touching
/// it. While the rotors turn: a landing's episode (a landing's, the full maneuver's
/// first) is `land`, so its first contact is the touchdown; a takeoff's (a
/// takeoff's, the full maneuver's second) is `spin_up` on the slope and `takeoff`
/// from the liftoff on. Once they stopped after having turned: `motors_off`. The
/// controller's `tethered_hover` and `abort` are not visible on the wire.
pub fn inferred_phase(scenario: Scenario, spinning: bool, spins: u32, lifted: bool) -> Phase {
    if !spinning {
        return if spins == 0 {
            scenario.initial_phase()
        } else {
            Phase::MotorsOff
        };
    }
    let takeoff = match scenario {
        Scenario::Landing => false,
        Scenario::Takeoff => true,
        Scenario::Full => spins >= 2,
    };
    match (takeoff, lifted) {
        (false, _) => Phase::Land,
        (true, false) => Phase::SpinUp,
        (true, true) => Phase::Takeoff,
    }
}

/// See the module doc.
pub struct EmulatorLogic {
    scenario: Scenario,
    dt_s: f64,
    origin_ns: u64,
    k: u64,
    /// The physics step at which the plant was released.
    released_at: Option<u64>,
    plant: Plant,
    sensors: Sensors,
    referee: Referee,
    held: SensorTruth,
    rotor_speed_radps: [f64; 4],
    armed: bool,
    /// Spinning episodes of the rotors begun, and this step's spinning.
    spins: u32,
    spinning: bool,
    /// In this episode: the vehicle touched the slope; then it left it.
    touched: bool,
    lifted: bool,
    /// The plant at the companion's last setpoint ([`EmulatorLogic::on_setpoint`]).
    commanded: Option<incline_sim::PlantState>,
    /// Mission time of the last setpoint once the companion stopped, s.
    stopped_at_s: Option<f64>,
    dropouts_s: Vec<[f64; 2]>,
    done: bool,
}

impl EmulatorLogic {
    pub fn new(
        cfg: &Config,
        scenario: Scenario,
    ) -> Result<EmulatorLogic, crate::world::WorldError> {
        let world = World::new(cfg, scenario)?;
        let s0 = world.plant.state;
        Ok(EmulatorLogic {
            scenario,
            dt_s: cfg.sim.physics.dt_s,
            origin_ns: 0,
            k: 0,
            released_at: None,
            held: SensorTruth {
                pos_world_m: s0.pos_world_m,
                world_from_body: s0.world_from_body,
                rate_body_radps: Vector3::zeros(),
                accel_world_mps2: Vector3::zeros(),
            },
            rotor_speed_radps: s0.rotor_speed_radps,
            armed: scenario.starts_flying(),
            spins: 0,
            spinning: false,
            touched: false,
            lifted: false,
            commanded: None,
            stopped_at_s: None,
            referee: Referee::new(cfg, &world),
            plant: world.plant,
            sensors: Sensors::new(&cfg.sim.sensors, cfg.sim.seed),
            dropouts_s: cfg.emulate.mocap_dropouts_s.clone(),
            done: false,
        })
    }

    /// Simulated time 0 on CLOCK_MONOTONIC, ns.
    pub fn set_origin_ns(&mut self, origin_ns: u64) {
        self.origin_ns = origin_ns;
    }

    /// The plant flies from the next physics step on (the autopilot took it).
    /// Idempotent.
    pub fn release(&mut self) {
        if self.released_at.is_none() {
            self.released_at = Some(self.k);
        }
    }

    pub fn released(&self) -> bool {
        self.released_at.is_some()
    }

    /// Mission time (since the release) of step `k`, s.
    fn mission_s(&self, k: u64) -> f64 {
        self.released_at
            .map_or(0.0, |r| k.saturating_sub(r) as f64 * self.dt_s)
    }

    /// Mission time now, s (0 before the release).
    pub fn mission_time_s(&self) -> f64 {
        self.mission_s(self.k)
    }

    /// The autopilot's rotor speeds (`None`: disarmed, rotors stopped); applied from
    /// the next step on, only once released.
    pub fn on_autopilot(&mut self, rotor_speed_radps: Option<[f64; 4]>) {
        if !self.released() {
            return;
        }
        match rotor_speed_radps {
            Some(w) => {
                self.rotor_speed_radps = w;
                self.armed = true;
            }
            None => {
                self.rotor_speed_radps = [0.0; 4];
                self.armed = false;
            }
        }
    }

    fn in_dropout(&self, t_s: f64) -> bool {
        self.released()
            && self
                .dropouts_s
                .iter()
                .any(|w| t_s >= w[0] && t_s < w[0] + w[1])
    }

    /// Takes the physics steps up to `deadline_ns`; `out` sees every sensor message
    /// (stamped on the monotonic clock) and phase event.
    pub fn advance_to(&mut self, deadline_ns: u64, out: &mut impl FnMut(EmulatorOutput)) {
        let elapsed_ns = deadline_ns.saturating_sub(self.origin_ns);
        let target = (elapsed_ns as f64 / (self.dt_s * 1e9) + 1e-6).floor() as u64;
        while self.k < target {
            self.k += 1;
            self.step_once(out);
        }
    }

    fn step_once(&mut self, out: &mut impl FnMut(EmulatorOutput)) {
        let t_sim_ns = (self.k as f64 * self.dt_s * 1e9).round() as u64;
        let flying = self.released() && !self.done;
        let sensed = if flying {
            self.plant.step(&self.rotor_speed_radps, self.armed);
            let spinning = self.armed && self.rotor_speed_radps.iter().any(|w| *w > 1.0);
            if spinning && !self.spinning {
                self.spins += 1;
                self.touched = false;
                self.lifted = false;
            }
            self.spinning = spinning;
            if spinning {
                let contacts = self.plant.forces().contacts;
                self.touched |= contacts > 0;
                self.lifted |= self.touched && contacts == 0;
            }
            let phase = inferred_phase(self.scenario, spinning, self.spins, self.lifted);
            let t_s = self.mission_s(self.k);
            if let Some(p) = self.referee.on_step(t_s, phase, &self.plant) {
                out(EmulatorOutput::Phase(p, t_s));
            }
            if self.referee.done() {
                self.done = true;
                out(EmulatorOutput::Done(t_s));
            }
            let s = self.plant.state;
            let f = *self.plant.forces();
            self.sensors.update(
                t_sim_ns,
                &SensorTruth {
                    pos_world_m: s.pos_world_m,
                    world_from_body: s.world_from_body,
                    rate_body_radps: s.rate_body_radps,
                    accel_world_mps2: f.accel_world_mps2,
                },
            )
        } else if self.released() {
            // After the end: the vehicle stays where it came to rest.
            let s = self.plant.state;
            self.sensors.update(
                t_sim_ns,
                &SensorTruth {
                    pos_world_m: s.pos_world_m,
                    world_from_body: s.world_from_body,
                    rate_body_radps: Vector3::zeros(),
                    accel_world_mps2: Vector3::zeros(),
                },
            )
        } else {
            self.sensors.update(t_sim_ns, &self.held)
        };
        if let Some(mut m) = sensed.mocap {
            m.header.sample_time_ns += self.origin_ns;
            if self.in_dropout(self.mission_time_s()) {
                out(EmulatorOutput::MocapDropped(m));
            } else {
                out(EmulatorOutput::Mocap(m));
            }
        }
        if let Some(mut imu) = sensed.imu {
            imu.header.sample_time_ns += self.origin_ns;
            out(EmulatorOutput::Imu(imu));
        }
    }

    /// The IMU of the vehicle at rest now (before the first sensor output).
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

    pub fn done(&self) -> bool {
        self.done
    }

    /// A setpoint of the companion arrived (it commands the plant as it is now).
    pub fn on_setpoint(&mut self) {
        if self.released() && !self.done {
            self.commanded = Some(self.plant.state);
        }
    }

    /// The companion stopped commanding (the autopilot's offboard-loss failsafe
    /// engaged): the flight judged ends at its last setpoint; nothing after it
    /// (what the failsafe flies) counts. The mission time of that setpoint.
    pub fn companion_stopped(&mut self, last_setpoint_mission_s: f64) {
        if self.released() && !self.done {
            self.done = true;
            self.stopped_at_s = Some(last_setpoint_mission_s);
        }
    }

    /// Mission time of the companion's last setpoint, once it stopped, s.
    pub fn stopped_at_s(&self) -> Option<f64> {
        self.stopped_at_s
    }

    pub fn physics_steps(&self) -> u64 {
        self.k
    }

    /// The true position and attitude now (world, `[w, x, y, z]`).
    pub fn true_pose(&self) -> ([f64; 3], [f64; 4]) {
        let s = self.plant.state;
        let q = s.world_from_body.quaternion();
        (s.pos_world_m.into(), [q.w, q.i, q.j, q.k])
    }

    /// The referee's outcome; once the companion stopped, with the final figures of
    /// the plant at its last setpoint.
    pub fn outcome(&self) -> Outcome {
        match (self.stopped_at_s, self.commanded) {
            (Some(_), Some(state)) => {
                let mut at_last = self.plant.clone();
                at_last.state = state;
                self.referee.outcome(&at_last)
            }
            _ => self.referee.outcome(&self.plant),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ORIGIN_NS: u64 = 3_000_000_000;

    #[test]
    fn held_until_released_then_the_plant_flies() {
        let cfg = Config::default();
        let mut e = EmulatorLogic::new(&cfg, Scenario::Landing).unwrap();
        e.set_origin_ns(ORIGIN_NS);
        let (p0, _) = e.true_pose();
        let (mut imu, mut mocap) = (0, 0);
        e.advance_to(ORIGIN_NS + 2_000_000_000, &mut |o| match o {
            EmulatorOutput::Imu(_) => imu += 1,
            EmulatorOutput::Mocap(_) => mocap += 1,
            other => panic!("{other:?} before the release"),
        });
        assert!((995..=1005).contains(&imu), "{imu} IMU samples in 2 s");
        assert!((235..=245).contains(&mocap), "{mocap} mocap frames in 2 s");
        assert_eq!(e.true_pose().0, p0, "held still");
        // Rotors stopped before the release are not applied.
        e.on_autopilot(None);
        e.release();
        e.on_autopilot(None);
        let mut phases = Vec::new();
        e.advance_to(ORIGIN_NS + 2_500_000_000, &mut |o| {
            if let EmulatorOutput::Phase(p, _) = o {
                phases.push(p)
            }
        });
        let (p1, _) = e.true_pose();
        assert!(
            p1[2] < p0[2] - 0.05,
            "falls without thrust: {p1:?} vs {p0:?}"
        );
        assert!((e.mission_time_s() - 0.5).abs() < 1e-9);
        assert_eq!(phases, vec![Phase::Hover]);
    }

    #[test]
    fn dropout_windows_count_from_the_release() {
        let mut cfg = Config::default();
        cfg.emulate.mocap_dropouts_s = vec![[0.1, 0.2]];
        let mut e = EmulatorLogic::new(&cfg, Scenario::Landing).unwrap();
        e.set_origin_ns(ORIGIN_NS);
        let mut dropped = 0;
        e.advance_to(ORIGIN_NS + 500_000_000, &mut |o| {
            if let EmulatorOutput::MocapDropped(_) = o {
                dropped += 1
            }
        });
        assert_eq!(dropped, 0, "no window before the release");
        e.release();
        let hover = e.plant.state.rotor_speed_radps;
        e.on_autopilot(Some(hover));
        e.advance_to(ORIGIN_NS + 1_000_000_000, &mut |o| {
            if let EmulatorOutput::MocapDropped(_) = o {
                dropped += 1
            }
        });
        // 0.2 s at 120 Hz.
        assert!((23..=25).contains(&dropped), "{dropped}");
    }

    #[test]
    fn the_inferred_phase_follows_the_rotors_and_the_contact() {
        use Scenario::*;
        assert_eq!(inferred_phase(Landing, false, 0, false), Phase::Hover);
        assert_eq!(inferred_phase(Landing, true, 1, false), Phase::Land);
        assert_eq!(inferred_phase(Landing, false, 1, false), Phase::MotorsOff);
        assert_eq!(inferred_phase(Takeoff, false, 0, false), Phase::MotorsOff);
        assert_eq!(inferred_phase(Takeoff, true, 1, false), Phase::SpinUp);
        assert_eq!(inferred_phase(Takeoff, true, 1, true), Phase::Takeoff);
        assert_eq!(inferred_phase(Takeoff, false, 1, true), Phase::MotorsOff);
        // The full maneuver: lands on its first episode, takes off on its second.
        assert_eq!(inferred_phase(Full, true, 1, true), Phase::Land);
        assert_eq!(inferred_phase(Full, false, 1, true), Phase::MotorsOff);
        assert_eq!(inferred_phase(Full, true, 2, false), Phase::SpinUp);
        assert_eq!(inferred_phase(Full, true, 2, true), Phase::Takeoff);
    }
}
