//! `incline fly`'s pre-arm checks (issue 13): nothing arms before every one passes,
//! and a refusal names the check that failed. Pure: the launcher hands in the
//! newest samples of the run's topics and the time.
//! - [`PrearmCheck::MocapFresh`]: a pose arrived and its capture is younger than
//!   `mocap.gate.timeout_s`;
//! - [`PrearmCheck::AutopilotHeartbeat`]: the bridge saw the autopilot's heartbeat
//!   and the link is not lost;
//! - [`PrearmCheck::EstimatorConverged`]: a fresh estimate, mocap corrections
//!   applied (not degraded), position and attitude standard deviations below
//!   [`MAX_POS_STD_M`] / [`MAX_ATT_STD_DEG`], and it agrees with the mocap within
//!   [`MAX_EST_MOCAP_M`];
//! - [`PrearmCheck::TetherConsistent`]: the vehicle is where the scenario starts
//!   (within [`MAX_START_OFFSET_M`] of the planned start) and, when the scenario
//!   starts hanging on the tether (landing), the estimator sees the link taut.

use incline_controller::Scenario;
use incline_runtime::msg::{LinkStatus, MocapPose, StateEstimate};
use nalgebra::Vector3;

use crate::config::Config;
use crate::world::World;

/// Estimated position standard deviation that counts as converged, m (per axis).
pub const MAX_POS_STD_M: f64 = 0.005;
/// Estimated attitude standard deviation that counts as converged, deg (per axis).
pub const MAX_ATT_STD_DEG: f64 = 1.0;
/// Estimate and mocap may differ this much before arming, m.
pub const MAX_EST_MOCAP_M: f64 = 0.02;
/// The vehicle must be this close to the scenario's start, m.
pub const MAX_START_OFFSET_M: f64 = 0.10;
/// An estimate older than this is not fresh, ns.
const ESTIMATE_MAX_AGE_NS: u64 = 50_000_000;

/// One check, named as the refusal names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PrearmCheck {
    MocapFresh,
    AutopilotHeartbeat,
    EstimatorConverged,
    TetherConsistent,
}

impl PrearmCheck {
    pub const ALL: [PrearmCheck; 4] = [
        PrearmCheck::MocapFresh,
        PrearmCheck::AutopilotHeartbeat,
        PrearmCheck::EstimatorConverged,
        PrearmCheck::TetherConsistent,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PrearmCheck::MocapFresh => "mocap fresh",
            PrearmCheck::AutopilotHeartbeat => "autopilot heartbeat",
            PrearmCheck::EstimatorConverged => "estimator converged",
            PrearmCheck::TetherConsistent => "tether consistent",
        }
    }
}

/// The newest samples the launcher saw (`None`: never).
#[derive(Clone, Copy, Debug, Default)]
pub struct PrearmInputs {
    pub now_ns: u64,
    pub mocap: Option<MocapPose>,
    pub mocap_received: u64,
    pub estimate: Option<StateEstimate>,
    pub link: Option<LinkStatus>,
}

/// Each check's result: `Ok(what was seen)` or `Err(why not)`.
#[derive(Clone, Debug)]
pub struct PrearmVerdict(pub Vec<(PrearmCheck, Result<String, String>)>);

impl PrearmVerdict {
    pub fn passed(&self) -> bool {
        self.0.iter().all(|(_, r)| r.is_ok())
    }

    /// The first failed check as "NAME: why".
    pub fn failed(&self) -> Option<String> {
        self.0.iter().find_map(|(c, r)| match r {
            Err(why) => Some(format!("{}: {why}", c.name())),
            Ok(_) => None,
        })
    }

    pub fn result(&self, check: PrearmCheck) -> Option<&Result<String, String>> {
        self.0.iter().find(|(c, _)| *c == check).map(|(_, r)| r)
    }

    /// Every check as "NAME (what)".
    pub fn summary(&self) -> String {
        self.0
            .iter()
            .map(|(c, r)| match r {
                Ok(s) => format!("{} ({s})", c.name()),
                Err(s) => format!("{} FAILED ({s})", c.name()),
            })
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The checks of one configuration and scenario.
#[derive(Clone, Debug)]
pub struct Prearm {
    scenario: Scenario,
    source: String,
    rigid_body_id: i32,
    autopilot_url: String,
    mocap_timeout_ns: u64,
    start_pos: Vector3<f64>,
}

impl Prearm {
    pub fn new(cfg: &Config, scenario: Scenario) -> Result<Prearm, crate::world::WorldError> {
        let world = World::new(cfg, scenario)?;
        Ok(Prearm {
            scenario,
            source: cfg.mocap.source.clone(),
            rigid_body_id: cfg.mocap.rigid_body_id,
            autopilot_url: cfg.bridge.autopilot_url.clone(),
            mocap_timeout_ns: (cfg.mocap.gate.timeout_s * 1e9) as u64,
            start_pos: world.initial_state().pos_world_m,
        })
    }

    pub fn check(&self, i: &PrearmInputs) -> PrearmVerdict {
        PrearmVerdict(
            PrearmCheck::ALL
                .iter()
                .map(|&c| {
                    let r = match c {
                        PrearmCheck::MocapFresh => self.mocap_fresh(i),
                        PrearmCheck::AutopilotHeartbeat => self.heartbeat(i),
                        PrearmCheck::EstimatorConverged => self.converged(i),
                        PrearmCheck::TetherConsistent => self.tether(i),
                    };
                    (c, r)
                })
                .collect(),
        )
    }

    fn mocap_fresh(&self, i: &PrearmInputs) -> Result<String, String> {
        let Some(m) = i.mocap else {
            return Err(format!(
                "no mocap: no pose of rigid body {} received from {}",
                self.rigid_body_id, self.source
            ));
        };
        let age = i.now_ns.saturating_sub(m.header.sample_time_ns);
        if age > self.mocap_timeout_ns {
            return Err(format!(
                "mocap stale: the newest pose is {:.0} ms old (mocap.gate.timeout_s = {:.0} ms)",
                age as f64 * 1e-6,
                self.mocap_timeout_ns as f64 * 1e-6
            ));
        }
        Ok(format!(
            "{:.1} ms old, {} poses",
            age as f64 * 1e-6,
            i.mocap_received
        ))
    }

    fn heartbeat(&self, i: &PrearmInputs) -> Result<String, String> {
        match i.link {
            Some(l) if l.last_heartbeat_ns != 0 && l.link_lost == 0 => Ok(format!(
                "{:.0} ms ago",
                i.now_ns.saturating_sub(l.last_heartbeat_ns) as f64 * 1e-6
            )),
            Some(l) if l.last_heartbeat_ns != 0 => Err(format!(
                "the autopilot's heartbeat on {} was lost",
                self.autopilot_url
            )),
            _ => Err(format!("no autopilot heartbeat on {}", self.autopilot_url)),
        }
    }

    fn converged(&self, i: &PrearmInputs) -> Result<String, String> {
        let Some(e) = i.estimate else {
            return Err("no estimate yet (needs IMU from the autopilot and mocap)".into());
        };
        let age = i.now_ns.saturating_sub(e.header.publish_time_ns);
        if age > ESTIMATE_MAX_AGE_NS {
            return Err(format!(
                "the newest estimate is {:.0} ms old (no IMU from the autopilot?)",
                age as f64 * 1e-6
            ));
        }
        if e.degraded != 0 {
            return Err("no mocap correction applied recently (degraded)".into());
        }
        let c = &e.covariance_diag;
        let pos_std = (0..3).map(|k| c[k].max(0.0).sqrt()).fold(0.0, f64::max);
        let att_std = (6..9)
            .map(|k| c[k].max(0.0).sqrt().to_degrees())
            .fold(0.0, f64::max);
        if !(pos_std.is_finite() && att_std.is_finite()) {
            return Err("non-finite covariance".into());
        }
        if pos_std > MAX_POS_STD_M || att_std > MAX_ATT_STD_DEG {
            return Err(format!(
                "position std {:.1} mm (max {:.1}), attitude std {att_std:.2} deg (max {MAX_ATT_STD_DEG})",
                pos_std * 1e3,
                MAX_POS_STD_M * 1e3
            ));
        }
        if let Some(m) = i.mocap {
            let d = (Vector3::from(e.pos_world_m) - Vector3::from(m.pos_world_m)).norm();
            if d > MAX_EST_MOCAP_M {
                return Err(format!(
                    "the estimate is {:.1} mm from the mocap pose (max {:.0} mm)",
                    d * 1e3,
                    MAX_EST_MOCAP_M * 1e3
                ));
            }
        }
        Ok(format!(
            "position std {:.2} mm, attitude std {att_std:.3} deg",
            pos_std * 1e3
        ))
    }

    fn tether(&self, i: &PrearmInputs) -> Result<String, String> {
        let Some(m) = i.mocap else {
            return Err("no mocap pose to check the vehicle's place".into());
        };
        let d = (Vector3::from(m.pos_world_m) - self.start_pos).norm();
        if d > MAX_START_OFFSET_M {
            return Err(format!(
                "the vehicle is {:.0} mm from where the {} scenario starts (max {:.0} mm)",
                d * 1e3,
                self.scenario.name(),
                MAX_START_OFFSET_M * 1e3
            ));
        }
        if self.scenario == Scenario::Landing {
            match i.estimate {
                Some(e) if e.taut != 0 => {}
                Some(_) => {
                    return Err(
                        "the landing starts hanging on the tether, but the link is slack".into(),
                    )
                }
                None => return Err("no estimate of the link yet".into()),
            }
        }
        Ok(format!("{:.1} mm from the start", d * 1e3))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use incline_runtime::msg::Header;

    const NOW: u64 = 10_000_000_000;

    fn good(cfg: &Config) -> (Prearm, PrearmInputs) {
        let p = Prearm::new(cfg, Scenario::Landing).unwrap();
        let pos: [f64; 3] = p.start_pos.into();
        let mocap = MocapPose {
            header: Header {
                sample_time_ns: NOW - 8_000_000,
                publish_time_ns: NOW - 2_000_000,
                seq: 1,
            },
            pos_world_m: pos,
            quat_world_from_body: [1.0, 0.0, 0.0, 0.0],
        };
        let mut est = StateEstimate {
            header: Header {
                sample_time_ns: NOW - 2_000_000,
                publish_time_ns: NOW - 1_000_000,
                seq: 1,
            },
            pos_world_m: pos,
            taut: 1,
            ..Default::default()
        };
        est.covariance_diag = [1e-6; 15];
        let link = LinkStatus {
            last_heartbeat_ns: NOW - 300_000_000,
            ..Default::default()
        };
        (
            p,
            PrearmInputs {
                now_ns: NOW,
                mocap: Some(mocap),
                mocap_received: 100,
                estimate: Some(est),
                link: Some(link),
            },
        )
    }

    #[test]
    fn all_pass_on_a_converged_vehicle_at_the_start() {
        let cfg = Config::default();
        let (p, i) = good(&cfg);
        let v = p.check(&i);
        assert!(v.passed(), "{}", v.summary());
        assert!(v.failed().is_none());
    }

    #[test]
    fn each_refusal_names_its_check() {
        let cfg = Config::default();
        let (p, good) = good(&cfg);
        let first = |i: &PrearmInputs| p.check(i).failed().unwrap();

        let i = PrearmInputs {
            mocap: None,
            ..good
        };
        assert!(
            first(&i).starts_with("mocap fresh: no mocap"),
            "{}",
            first(&i)
        );

        let mut i = good;
        i.now_ns += 500_000_000;
        i.estimate.as_mut().unwrap().header.publish_time_ns = i.now_ns;
        assert!(
            first(&i).starts_with("mocap fresh: mocap stale"),
            "{}",
            first(&i)
        );

        let i = PrearmInputs { link: None, ..good };
        assert!(
            first(&i).starts_with("autopilot heartbeat: no autopilot heartbeat"),
            "{}",
            first(&i)
        );
        let mut i = good;
        i.link.as_mut().unwrap().link_lost = 1;
        assert!(first(&i).contains("was lost"), "{}", first(&i));

        let mut i = good;
        i.estimate.as_mut().unwrap().covariance_diag[0] = 1e-3;
        assert!(
            first(&i).starts_with("estimator converged: position std"),
            "{}",
            first(&i)
        );
        let mut i = good;
        i.estimate.as_mut().unwrap().degraded = 1;
        assert!(
            first(&i).starts_with("estimator converged:"),
            "{}",
            first(&i)
        );

        let mut i = good;
        i.estimate.as_mut().unwrap().taut = 0;
        assert!(first(&i).starts_with("tether consistent:"), "{}", first(&i));
        let mut i = good;
        i.mocap.as_mut().unwrap().pos_world_m[2] += 0.5;
        i.estimate.as_mut().unwrap().pos_world_m[2] += 0.5;
        assert!(
            first(&i).starts_with("tether consistent: the vehicle is 500 mm"),
            "{}",
            first(&i)
        );
    }
}
