//! The pose-quality gate: only poses that pass are published as [`MocapPose`].
//!
//! - Rejected, each counted in [`GateCounts`]: tracking-invalid, non-finite,
//!   out-of-order (sample time not after the last accepted one), jumping (position
//!   step beyond `max_speed_mps · dt + jump_margin_m`, or attitude step beyond
//!   `max_rate_radps · dt + jump_margin_rad`).
//! - Re-acquisition: after a jump, `reacquire_count` consecutive poses consistent
//!   with each other (same bounds) re-seed the gate, so one bad seed cannot lock it
//!   out; after a staleness gap the next valid pose seeds it.
//! - Staleness: [`Gate::stale`] tells whether the last accepted pose is older than
//!   `timeout_s` at a given time (the client process's "mocap age" check).
//! - Pure: times (ns, any monotonic clock) are arguments.

use incline_runtime::model::ParamError;
use incline_runtime::msg::{Header, MocapPose};
use serde::{Deserialize, Serialize};

/// Bounds of the gate. Defaults suit the paper's quadrotor at 120 Hz.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GateParams {
    /// A pose older than this (s) at use time is stale; (0, 10].
    pub timeout_s: f64,
    /// Fastest believable translation, m/s; (0, 100].
    pub max_speed_mps: f64,
    /// Fastest believable rotation, rad/s; (0, 100].
    pub max_rate_radps: f64,
    /// Position step always allowed on top of the speed bound (noise), m; [0, 1].
    pub jump_margin_m: f64,
    /// Attitude step always allowed on top of the rate bound, rad; [0, 1].
    pub jump_margin_rad: f64,
    /// Consecutive mutually consistent poses after a jump that re-seed; [1, 1000].
    pub reacquire_count: u32,
}

impl Default for GateParams {
    fn default() -> Self {
        Self {
            timeout_s: 0.1,
            max_speed_mps: 5.0,
            max_rate_radps: 10.0,
            jump_margin_m: 0.01,
            jump_margin_rad: 0.05,
            reacquire_count: 12,
        }
    }
}

impl GateParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        use incline_runtime::model::check_range;
        check_range("timeout_s", self.timeout_s, 1e-6, 10.0)?;
        check_range("max_speed_mps", self.max_speed_mps, 1e-6, 100.0)?;
        check_range("max_rate_radps", self.max_rate_radps, 1e-6, 100.0)?;
        check_range("jump_margin_m", self.jump_margin_m, 0.0, 1.0)?;
        check_range("jump_margin_rad", self.jump_margin_rad, 0.0, 1.0)?;
        if !(1..=1000).contains(&self.reacquire_count) {
            return Err(ParamError::new(
                "reacquire_count",
                format!("{} is outside [1, 1000]", self.reacquire_count),
            ));
        }
        Ok(())
    }
}

/// A candidate pose in our frames (after [`crate::frame::FrameMap::apply`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// When the sample was taken (receive time minus the reported latency), ns.
    pub sample_time_ns: u64,
    pub pos_world_m: [f64; 3],
    /// world_from_body `[w, x, y, z]`.
    pub quat_world_from_body: [f64; 4],
    pub tracking_valid: bool,
}

/// Why a pose was not published.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    TrackingInvalid,
    NonFinite,
    OutOfOrder,
    Jump,
}

/// Counters, for the report and the status line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct GateCounts {
    pub accepted: u64,
    pub tracking_invalid: u64,
    pub non_finite: u64,
    pub out_of_order: u64,
    pub jumps: u64,
    /// Re-seeds after a run of consistent poses following a jump.
    pub reacquired: u64,
    /// Transitions fresh → stale seen by [`Gate::stale`].
    pub stale_events: u64,
}

#[derive(Debug, Clone, Copy)]
struct Seen {
    t_ns: u64,
    pos: [f64; 3],
    quat: [f64; 4],
}

/// The gate's state: the last accepted pose and the run of rejected-but-consistent
/// poses after a jump.
#[derive(Debug, Clone)]
pub struct Gate {
    params: GateParams,
    last: Option<Seen>,
    run_last: Option<Seen>,
    run_len: u32,
    seq: u64,
    was_stale: bool,
    counts: GateCounts,
}

fn angle_between(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>().abs();
    let na: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| x * x).sum::<f64>().sqrt();
    2.0 * (dot / (na * nb)).clamp(0.0, 1.0).acos()
}

impl Gate {
    pub fn new(params: GateParams) -> Self {
        Self {
            params,
            last: None,
            run_last: None,
            run_len: 0,
            seq: 0,
            was_stale: true,
            counts: GateCounts::default(),
        }
    }

    pub fn counts(&self) -> GateCounts {
        self.counts
    }

    /// Sample time of the last accepted pose, ns.
    pub fn last_accepted_ns(&self) -> Option<u64> {
        self.last.map(|s| s.t_ns)
    }

    fn consistent(&self, from: &Seen, c: &Candidate) -> bool {
        let dt = c.sample_time_ns.saturating_sub(from.t_ns) as f64 * 1e-9;
        let dp = (0..3)
            .map(|i| (c.pos_world_m[i] - from.pos[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        let da = angle_between(&from.quat, &c.quat_world_from_body);
        dp <= self.params.max_speed_mps * dt + self.params.jump_margin_m
            && da <= self.params.max_rate_radps * dt + self.params.jump_margin_rad
    }

    /// Checks one candidate; an accepted one comes back as the wire pose, stamped
    /// with `publish_time_ns` and the next sequence number.
    pub fn check(&mut self, c: &Candidate, publish_time_ns: u64) -> Result<MocapPose, Rejection> {
        let verdict = self.verdict(c);
        match verdict {
            Ok(()) => {
                self.last = Some(Seen {
                    t_ns: c.sample_time_ns,
                    pos: c.pos_world_m,
                    quat: c.quat_world_from_body,
                });
                self.run_last = None;
                self.run_len = 0;
                self.counts.accepted += 1;
                self.seq += 1;
                Ok(MocapPose {
                    header: Header {
                        sample_time_ns: c.sample_time_ns,
                        publish_time_ns,
                        seq: self.seq,
                    },
                    pos_world_m: c.pos_world_m,
                    quat_world_from_body: c.quat_world_from_body,
                })
            }
            Err(r) => {
                match r {
                    Rejection::TrackingInvalid => self.counts.tracking_invalid += 1,
                    Rejection::NonFinite => self.counts.non_finite += 1,
                    Rejection::OutOfOrder => self.counts.out_of_order += 1,
                    Rejection::Jump => self.counts.jumps += 1,
                }
                Err(r)
            }
        }
    }

    fn verdict(&mut self, c: &Candidate) -> Result<(), Rejection> {
        if !c.tracking_valid {
            return Err(Rejection::TrackingInvalid);
        }
        if !(c
            .pos_world_m
            .iter()
            .chain(&c.quat_world_from_body)
            .all(|x| x.is_finite()))
        {
            return Err(Rejection::NonFinite);
        }
        let Some(last) = self.last else {
            return Ok(());
        };
        if c.sample_time_ns <= last.t_ns {
            return Err(Rejection::OutOfOrder);
        }
        let gap_s = (c.sample_time_ns - last.t_ns) as f64 * 1e-9;
        if gap_s > self.params.timeout_s {
            // After a staleness gap, the old pose bounds nothing: re-seed.
            return Ok(());
        }
        if self.consistent(&last, c) {
            return Ok(());
        }
        // A jump: does it continue a run of mutually consistent poses?
        let continues = self
            .run_last
            .as_ref()
            .is_some_and(|r| self.consistent(r, c));
        self.run_len = if continues { self.run_len + 1 } else { 1 };
        self.run_last = Some(Seen {
            t_ns: c.sample_time_ns,
            pos: c.pos_world_m,
            quat: c.quat_world_from_body,
        });
        if self.run_len >= self.params.reacquire_count {
            self.counts.reacquired += 1;
            return Ok(());
        }
        Err(Rejection::Jump)
    }

    /// Whether, at `now_ns`, the last accepted pose is older than the timeout (or
    /// none was ever accepted). Counts each fresh → stale transition.
    pub fn stale(&mut self, now_ns: u64) -> bool {
        let stale = match self.last {
            None => true,
            Some(s) => now_ns.saturating_sub(s.t_ns) as f64 * 1e-9 > self.params.timeout_s,
        };
        if stale && !self.was_stale {
            self.counts.stale_events += 1;
        }
        self.was_stale = stale;
        stale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const LEVEL: [f64; 4] = [0.0, 1.0, 0.0, 0.0];

    fn cand(t_ms: u64, x: f64) -> Candidate {
        Candidate {
            sample_time_ns: t_ms * MS,
            pos_world_m: [x, 0.0, 1.0],
            quat_world_from_body: LEVEL,
            tracking_valid: true,
        }
    }

    #[test]
    fn a_smooth_120hz_track_passes_with_sequence_numbers() {
        let mut g = Gate::new(GateParams::default());
        for k in 0..120u64 {
            // 1 m/s along x.
            let t = k * 1000 / 120;
            let p = g.check(&cand(t, t as f64 * 1e-3), t * MS + 1).unwrap();
            assert_eq!(p.header.seq, k + 1);
            assert_eq!(p.header.sample_time_ns, t * MS);
        }
        assert_eq!(g.counts().accepted, 120);
    }

    #[test]
    fn tracking_invalid_and_non_finite_are_rejected_and_counted() {
        let mut g = Gate::new(GateParams::default());
        let mut c = cand(0, 0.0);
        c.tracking_valid = false;
        assert_eq!(g.check(&c, 0), Err(Rejection::TrackingInvalid));
        let mut c = cand(1, f64::NAN);
        assert_eq!(g.check(&c, 0), Err(Rejection::NonFinite));
        c.pos_world_m[0] = 0.0;
        c.quat_world_from_body[0] = f64::INFINITY;
        assert_eq!(g.check(&c, 0), Err(Rejection::NonFinite));
        let n = g.counts();
        assert_eq!((n.tracking_invalid, n.non_finite, n.accepted), (1, 2, 0));
    }

    #[test]
    fn a_position_jump_is_rejected_then_a_consistent_run_reacquires() {
        let p = GateParams::default();
        let mut g = Gate::new(p);
        g.check(&cand(0, 0.0), 0).unwrap();
        g.check(&cand(8, 0.001), 0).unwrap();
        // 0.5 m in 8 ms: 62 m/s.
        assert_eq!(g.check(&cand(16, 0.5), 0), Err(Rejection::Jump));
        // A single outlier: the next good pose passes against the last accepted one.
        g.check(&cand(25, 0.002), 0).unwrap();
        // Now the body "teleports" for good (e.g. a re-labelled rigid body): after
        // reacquire_count consistent poses the gate follows.
        let mut accepted_at = None;
        for k in 0..30u64 {
            let t = 33 + 8 * k;
            if g.check(&cand(t, 2.0), 0).is_ok() {
                accepted_at = Some(k);
                break;
            }
        }
        assert_eq!(accepted_at, Some(p.reacquire_count as u64 - 1));
        let n = g.counts();
        assert_eq!(n.jumps, 1 + p.reacquire_count as u64 - 1);
        assert_eq!(n.reacquired, 1);
    }

    #[test]
    fn an_attitude_jump_is_rejected() {
        let mut g = Gate::new(GateParams::default());
        g.check(&cand(0, 0.0), 0).unwrap();
        let mut c = cand(8, 0.0);
        // 90° about z in 8 ms.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        c.quat_world_from_body = [0.0, h, h, 0.0];
        assert_eq!(g.check(&c, 0), Err(Rejection::Jump));
        // The same attitude with the sign flipped is not a jump.
        let mut c = cand(16, 0.0);
        c.quat_world_from_body = [0.0, -1.0, 0.0, 0.0];
        assert!(g.check(&c, 0).is_ok());
    }

    #[test]
    fn out_of_order_and_duplicate_samples_are_rejected() {
        let mut g = Gate::new(GateParams::default());
        g.check(&cand(10, 0.0), 0).unwrap();
        assert_eq!(g.check(&cand(10, 0.0), 0), Err(Rejection::OutOfOrder));
        assert_eq!(g.check(&cand(5, 0.0), 0), Err(Rejection::OutOfOrder));
        assert_eq!(g.counts().out_of_order, 2);
    }

    #[test]
    fn staleness_follows_the_timeout_and_counts_transitions() {
        let p = GateParams::default();
        let mut g = Gate::new(p);
        assert!(g.stale(0), "nothing accepted yet");
        g.check(&cand(0, 0.0), 0).unwrap();
        assert!(!g.stale(50 * MS));
        assert!(!g.stale(100 * MS));
        assert!(g.stale(101 * MS));
        assert!(g.stale(200 * MS));
        assert_eq!(g.counts().stale_events, 1);
        // After a gap longer than the timeout, a far-away pose re-seeds (no jump).
        g.check(&cand(1000, 3.0), 0).unwrap();
        assert!(!g.stale(1000 * MS));
        assert_eq!(g.counts().jumps, 0);
    }

    #[test]
    fn params_validate_names_the_key() {
        let mut p = GateParams::default();
        assert!(p.validate().is_ok());
        p.max_speed_mps = -1.0;
        assert_eq!(p.validate().unwrap_err().key, "max_speed_mps");
        let p = GateParams {
            reacquire_count: 0,
            ..GateParams::default()
        };
        assert_eq!(p.validate().unwrap_err().key, "reacquire_count");
    }
}
