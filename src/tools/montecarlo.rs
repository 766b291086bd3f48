//! `incline montecarlo`: how robust is the tethered landing to model errors?
//!
//! Each run draws the controller's (and estimator's) belief errors — mass, inertia,
//! slope tilt, anchor position — and an unmodelled cable offset on the plant, all
//! scaled by an error level, and flies the scenario on the simulated clock with its
//! own sensor seed. A landing succeeds when Cond.1–5 hold within twice the nominal
//! landing bounds. A takeoff ([`takeoff_verdict`]) is safe when the vehicle lifted off
//! without sliding or tipping on the slope, kept the tension and reached the tethered
//! hover without an abort, and succeeds when that hover is within twice the takeoff
//! test's bounds; the full maneuver is its landing, then its takeoff. Runs are spread
//! over threads; results are in run order, so a seed gives the same table whatever
//! the thread count.

use crate::closed_loop::run;
use crate::config::{Config, ModelError};
use crate::report::Report;
use incline_controller::Scenario;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Error bounds at level 1 (the paper's "model not very accurate").
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorBounds {
    pub mass_frac: f64,
    pub inertia_frac: f64,
    pub tilt_deg: f64,
    pub anchor_m: f64,
    pub cable_offset_m: f64,
}

impl Default for ErrorBounds {
    fn default() -> Self {
        Self {
            mass_frac: 0.2,
            inertia_frac: 0.3,
            tilt_deg: 3.0,
            anchor_m: 0.02,
            cable_offset_m: 0.01,
        }
    }
}

/// The model errors [`ErrorBounds::only`] can keep (`incline montecarlo --only`).
pub const ERROR_KINDS: [&str; 5] = ["mass", "inertia", "tilt", "anchor", "cable"];

impl ErrorBounds {
    /// These bounds with every error but `kind` (one of [`ERROR_KINDS`]) set to zero:
    /// the campaign draws the same random numbers, so run i of `--only mass` has
    /// the same mass error as run i of the full campaign and nothing else.
    pub fn only(&self, kind: &str) -> Option<ErrorBounds> {
        let zero = ErrorBounds {
            mass_frac: 0.0,
            inertia_frac: 0.0,
            tilt_deg: 0.0,
            anchor_m: 0.0,
            cable_offset_m: 0.0,
        };
        Some(match kind {
            "mass" => ErrorBounds {
                mass_frac: self.mass_frac,
                ..zero
            },
            "inertia" => ErrorBounds {
                inertia_frac: self.inertia_frac,
                ..zero
            },
            "tilt" => ErrorBounds {
                tilt_deg: self.tilt_deg,
                ..zero
            },
            "anchor" => ErrorBounds {
                anchor_m: self.anchor_m,
                ..zero
            },
            "cable" => ErrorBounds {
                cable_offset_m: self.cable_offset_m,
                ..zero
            },
            _ => return None,
        })
    }
}

/// The landing bounds a run must meet (twice the nominal ones by default).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SuccessBounds {
    pub position_m: f64,
    pub attitude_deg: f64,
    pub speed_mps: f64,
    pub rate_dps: f64,
    pub min_tension_n: f64,
    pub slide_m: f64,
    /// Takeoff, from the spin-up to liftoff: largest CoM displacement, m, and
    /// rotation of z_R, degrees, on the slope.
    pub takeoff_slide_m: f64,
    pub takeoff_tilt_deg: f64,
    /// Takeoff: the tethered hover at the end (distance from the configured hover
    /// about the true anchor, m;
    /// speed, m/s; ϑ_A error, degrees).
    pub hover_position_m: f64,
    pub hover_speed_mps: f64,
    pub hover_theta_a_deg: f64,
}

impl SuccessBounds {
    /// The core issue's bounds scaled by `factor`; for the takeoff, the takeoff
    /// test's hover bounds (tests/landing.rs: 1 cm, 1 cm/s, 1° of ϑ_A) and, on the
    /// slope before liftoff, the slide bound after the cut (1 mm) and 1° of
    /// rotation (the Cond.2 bound: the feet stay where they stood).
    pub fn nominal_times(factor: f64) -> Self {
        Self {
            position_m: 0.01 * factor,
            attitude_deg: 1.0 * factor,
            speed_mps: 0.05 * factor,
            rate_dps: 5.0 * factor,
            min_tension_n: 0.5 / factor,
            slide_m: 1e-3 * factor,
            takeoff_slide_m: 1e-3 * factor,
            takeoff_tilt_deg: 1.0 * factor,
            hover_position_m: 0.01 * factor,
            hover_speed_mps: 0.01 * factor,
            hover_theta_a_deg: 1.0 * factor,
        }
    }
}

/// Which landing condition a run broke first (paper Sec. III).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Ok,
    /// No touchdown, or an abort (reason in the run).
    NoTouchdown,
    /// Cond.1: touchdown position.
    Position,
    /// Cond.2: touchdown attitude.
    Attitude,
    /// Cond.3: touchdown speed or angular rate.
    Speed,
    /// Cond.4 (inclined hover on a taut tether): tension fell too low.
    Tension,
    /// Cond.5: moved or lifted after the motors were cut.
    Stay,
    /// Takeoff: never lifted off (or aborted before), without sliding or tipping.
    NoLiftoff,
    /// Takeoff: slid on the slope before liftoff.
    Slid,
    /// Takeoff: tipped on the slope before liftoff.
    Tipped,
    /// Takeoff: lifted off but aborted or never reached the tethered hover.
    NoHover,
    /// Takeoff: the tethered hover outside its bounds.
    Hover,
}

/// One run.
#[derive(Debug, Clone, Serialize)]
pub struct McRun {
    pub index: usize,
    pub level: f64,
    pub seed: u64,
    pub model_error: ModelError,
    /// Cond.1–5 within the success bounds.
    pub verdict: Verdict,
    /// The verdict with the Cond.1 bound widened by this run's anchor and cable
    /// errors and the Cond.2 bound by its tilt error: what the controller can do
    /// with the geometry it believes (a landing point or a slope normal that is
    /// wrong by x cannot be met better than x without sensing them).
    pub verdict_within_model_error: Verdict,
    /// Safe landing: Cond.3–5 (speed, tension, stays) without an abort, wherever
    /// and however tilted it touched down.
    pub safe: bool,
    pub position_error_m: Option<f64>,
    pub attitude_error_deg: Option<f64>,
    pub speed_mps: Option<f64>,
    pub angular_rate_dps: Option<f64>,
    pub slide_m: Option<f64>,
    /// Takeoff figures (takeoff and full scenarios).
    pub slide_before_liftoff_m: Option<f64>,
    pub tilt_before_liftoff_deg: Option<f64>,
    pub hover_error_m: Option<f64>,
    pub min_tension_n: f64,
    pub abort_reason: Option<String>,
    /// Pulses the settle's swing damping gave (None: it did not run).
    pub swing_pulses: Option<u32>,
}

/// Percentiles of a touchdown figure over the runs that touched down.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct Spread {
    pub p50: f64,
    pub p95: f64,
    pub max: f64,
}

fn spread(mut v: Vec<f64>) -> Spread {
    if v.is_empty() {
        return Spread::default();
    }
    v.sort_by(f64::total_cmp);
    let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    Spread {
        p50: at(0.5),
        p95: at(0.95),
        max: v[v.len() - 1],
    }
}

/// All runs of one error level.
#[derive(Debug, Clone, Serialize)]
pub struct McLevel {
    pub level: f64,
    pub runs: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Share of runs that succeed within bounds widened by their own model error.
    pub within_model_error_rate: f64,
    /// Share of safe landings (Cond.3–5, no abort).
    pub safe_rate: f64,
    /// Count of runs per verdict.
    pub verdicts: Vec<(Verdict, usize)>,
    pub position_error_m: Spread,
    pub attitude_error_deg: Spread,
    pub speed_mps: Spread,
    pub slide_m: Spread,
    pub slide_before_liftoff_m: Spread,
    pub tilt_before_liftoff_deg: Spread,
    pub hover_error_m: Spread,
}

#[derive(Debug, Clone, Serialize)]
pub struct McReport {
    pub scenario: &'static str,
    pub runs_per_level: usize,
    pub seed: u64,
    pub bounds_at_level_1: ErrorBounds,
    pub success_bounds: SuccessBounds,
    pub levels: Vec<McLevel>,
    pub runs: Vec<McRun>,
    pub wall_time_s: f64,
}

/// Draws the model errors of one run at `level`.
pub fn draw(rng: &mut ChaCha8Rng, bounds: &ErrorBounds, level: f64) -> ModelError {
    let mut u = || rng.random_range(-1.0..=1.0);
    let mass_scale = 1.0 + bounds.mass_frac * level * u();
    let inertia_scale = 1.0 + bounds.inertia_frac * level * u();
    let tilt_offset_deg = bounds.tilt_deg * level * u();
    let anchor_offset_m = [u(), u(), u()].map(|x| x * bounds.anchor_m * level);
    // A cable offset of the given length in a random body direction.
    let dir = nalgebra::Vector3::new(u(), u(), u())
        .try_normalize(1e-9)
        .unwrap_or(nalgebra::Vector3::x());
    let cable_offset_body_m = (dir * bounds.cable_offset_m * level).into();
    ModelError {
        mass_scale,
        inertia_scale,
        tilt_offset_deg,
        anchor_offset_m,
        cable_offset_body_m,
    }
}

/// The verdict on one report, by its scenario: the landing's ([`landing_verdict`]),
/// the takeoff's ([`takeoff_verdict`]), or for the full maneuver the landing's and,
/// when that holds, the takeoff's.
pub fn verdict(r: &Report, b: &SuccessBounds) -> Verdict {
    match r.scenario {
        "takeoff" => takeoff_verdict(r, b),
        "full" => {
            // An abort after the motors were cut belongs to the takeoff.
            let took_off = r.phases.iter().any(|p| p.name == "spin_up");
            match landing_verdict(r, b, !took_off) {
                Verdict::Ok => takeoff_verdict(r, b),
                v => v,
            }
        }
        _ => landing_verdict(r, b, true),
    }
}

/// The takeoff from the slope: lifted off, neither slid nor tipped before, reached
/// the tethered hover without an abort, kept the tension, and that hover within
/// the bounds.
pub fn takeoff_verdict(r: &Report, b: &SuccessBounds) -> Verdict {
    let Some(k) = r.takeoff.as_ref() else {
        return Verdict::NoLiftoff;
    };
    // Measured from the spin-up to liftoff, or to the end when it never lifted off.
    if k.slide_before_liftoff_m > b.takeoff_slide_m {
        return Verdict::Slid;
    }
    if k.tilt_before_liftoff_deg > b.takeoff_tilt_deg {
        return Verdict::Tipped;
    }
    if k.liftoff_time_s.is_none() {
        return Verdict::NoLiftoff;
    }
    if r.abort_reason.is_some() || !k.hovering {
        return Verdict::NoHover;
    }
    if r.min_tension_n < b.min_tension_n {
        return Verdict::Tension;
    }
    if k.final_position_error_m > b.hover_position_m
        || k.final_speed_mps > b.hover_speed_mps
        || k.final_theta_a_error_deg > b.hover_theta_a_deg
    {
        return Verdict::Hover;
    }
    Verdict::Ok
}

/// The landing: Cond.1–5 (`abort`: an abort fails it).
pub fn landing_verdict(r: &Report, b: &SuccessBounds, abort: bool) -> Verdict {
    let Some(t) = r.touchdown.as_ref() else {
        return Verdict::NoTouchdown;
    };
    if abort && r.abort_reason.is_some() {
        return Verdict::NoTouchdown;
    }
    if t.position_error_m > b.position_m {
        return Verdict::Position;
    }
    if t.attitude_error_deg > b.attitude_deg {
        return Verdict::Attitude;
    }
    if t.speed_mps > b.speed_mps || t.angular_rate_dps > b.rate_dps {
        return Verdict::Speed;
    }
    if r.min_tension_n < b.min_tension_n && r.analysis.tether_holds_after_touchdown {
        return Verdict::Tension;
    }
    match r.after_motors_off.as_ref() {
        Some(a) if a.slide_m <= b.slide_m && !a.lifted && r.landed => Verdict::Ok,
        _ => Verdict::Stay,
    }
}

impl SuccessBounds {
    /// These bounds with Cond.1 widened by the anchor and cable errors of `me` and
    /// Cond.2 by its tilt error; the takeoff's hover position (planned on the
    /// believed anchor) by the anchor and cable errors.
    pub fn widened_by(&self, me: &ModelError) -> SuccessBounds {
        let norm = |v: &[f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let geometry_m = norm(&me.anchor_offset_m) + norm(&me.cable_offset_body_m);
        SuccessBounds {
            position_m: self.position_m + geometry_m,
            attitude_deg: self.attitude_deg + me.tilt_offset_deg.abs(),
            hover_position_m: self.hover_position_m + geometry_m,
            ..*self
        }
    }

    /// These bounds without Cond.1 and Cond.2 (a safe landing anywhere) and without
    /// the takeoff's hover bounds (a safe takeoff into any tethered hover).
    pub fn safe_only(&self) -> SuccessBounds {
        SuccessBounds {
            position_m: f64::INFINITY,
            attitude_deg: f64::INFINITY,
            hover_position_m: f64::INFINITY,
            hover_speed_mps: f64::INFINITY,
            hover_theta_a_deg: f64::INFINITY,
            ..*self
        }
    }
}

/// Options of a campaign.
#[derive(Debug, Clone)]
pub struct McOptions {
    pub runs_per_level: usize,
    pub levels: Vec<f64>,
    pub seed: u64,
    pub jobs: usize,
    pub scenario: Scenario,
    pub bounds: ErrorBounds,
    pub success: SuccessBounds,
}

/// The takeoff record of a run that lifted off.
fn lifted(r: &Report) -> Option<&crate::report::Takeoff> {
    r.takeoff.as_ref().filter(|k| k.liftoff_time_s.is_some())
}

/// Runs the campaign; `progress` is called once per finished run.
pub fn campaign(base: &Config, opts: &McOptions, progress: &(dyn Fn() + Sync)) -> McReport {
    let wall = std::time::Instant::now();
    let total = opts.runs_per_level * opts.levels.len();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<McRun>>> = Mutex::new(vec![None; total]);
    std::thread::scope(|scope| {
        for _ in 0..opts.jobs.max(1) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= total {
                    break;
                }
                let level = opts.levels[i / opts.runs_per_level];
                let seed = opts.seed.wrapping_add(i as u64);
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d63_6172_6c6f);
                let me = draw(&mut rng, &opts.bounds, level);
                let mut cfg = base.clone();
                cfg.model_error = me.clone();
                cfg.sim.seed = seed;
                let run_result = run(&cfg, opts.scenario, |_| {});
                let out = match run_result {
                    Ok(r) => McRun {
                        verdict_within_model_error: verdict(&r, &opts.success.widened_by(&me)),
                        safe: verdict(&r, &opts.success.safe_only()) == Verdict::Ok,
                        index: i,
                        level,
                        seed,
                        model_error: me,
                        verdict: verdict(&r, &opts.success),
                        position_error_m: r.touchdown.as_ref().map(|t| t.position_error_m),
                        attitude_error_deg: r.touchdown.as_ref().map(|t| t.attitude_error_deg),
                        speed_mps: r.touchdown.as_ref().map(|t| t.speed_mps),
                        angular_rate_dps: r.touchdown.as_ref().map(|t| t.angular_rate_dps),
                        slide_m: r.after_motors_off.as_ref().map(|a| a.slide_m),
                        slide_before_liftoff_m: lifted(&r).map(|k| k.slide_before_liftoff_m),
                        tilt_before_liftoff_deg: lifted(&r).map(|k| k.tilt_before_liftoff_deg),
                        hover_error_m: lifted(&r)
                            .filter(|k| k.hovering)
                            .map(|k| k.final_position_error_m),
                        min_tension_n: r.min_tension_n,
                        abort_reason: r.abort_reason.clone(),
                        swing_pulses: r.swing.as_ref().map(|s| s.pulses),
                    },
                    Err(e) => McRun {
                        index: i,
                        level,
                        seed,
                        model_error: me,
                        verdict: Verdict::NoTouchdown,
                        verdict_within_model_error: Verdict::NoTouchdown,
                        safe: false,
                        position_error_m: None,
                        attitude_error_deg: None,
                        speed_mps: None,
                        angular_rate_dps: None,
                        slide_m: None,
                        slide_before_liftoff_m: None,
                        tilt_before_liftoff_deg: None,
                        hover_error_m: None,
                        min_tension_n: 0.0,
                        abort_reason: Some(e.to_string()),
                        swing_pulses: None,
                    },
                };
                results.lock().unwrap_or_else(|p| p.into_inner())[i] = Some(out);
                progress();
            });
        }
    });
    let runs: Vec<McRun> = results
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .into_iter()
        .flatten()
        .collect();
    let levels = opts
        .levels
        .iter()
        .map(|&level| {
            let rs: Vec<&McRun> = runs.iter().filter(|r| r.level == level).collect();
            let successes = rs.iter().filter(|r| r.verdict == Verdict::Ok).count();
            let share = |n: usize| n as f64 / rs.len().max(1) as f64;
            let within = rs
                .iter()
                .filter(|r| r.verdict_within_model_error == Verdict::Ok)
                .count();
            let safe = rs.iter().filter(|r| r.safe).count();
            let kinds = [
                Verdict::Ok,
                Verdict::NoTouchdown,
                Verdict::Position,
                Verdict::Attitude,
                Verdict::Speed,
                Verdict::Tension,
                Verdict::Stay,
                Verdict::NoLiftoff,
                Verdict::Slid,
                Verdict::Tipped,
                Verdict::NoHover,
                Verdict::Hover,
            ];
            let verdicts = kinds
                .iter()
                .map(|k| (*k, rs.iter().filter(|r| r.verdict == *k).count()))
                .filter(|(_, n)| *n > 0)
                .collect();
            McLevel {
                level,
                runs: rs.len(),
                successes,
                success_rate: share(successes),
                within_model_error_rate: share(within),
                safe_rate: share(safe),
                verdicts,
                position_error_m: spread(rs.iter().filter_map(|r| r.position_error_m).collect()),
                attitude_error_deg: spread(
                    rs.iter().filter_map(|r| r.attitude_error_deg).collect(),
                ),
                speed_mps: spread(rs.iter().filter_map(|r| r.speed_mps).collect()),
                slide_m: spread(rs.iter().filter_map(|r| r.slide_m).collect()),
                slide_before_liftoff_m: spread(
                    rs.iter().filter_map(|r| r.slide_before_liftoff_m).collect(),
                ),
                tilt_before_liftoff_deg: spread(
                    rs.iter()
                        .filter_map(|r| r.tilt_before_liftoff_deg)
                        .collect(),
                ),
                hover_error_m: spread(rs.iter().filter_map(|r| r.hover_error_m).collect()),
            }
        })
        .collect();
    McReport {
        scenario: opts.scenario.name(),
        runs_per_level: opts.runs_per_level,
        seed: opts.seed,
        bounds_at_level_1: opts.bounds,
        success_bounds: opts.success,
        levels,
        runs,
        wall_time_s: wall.elapsed().as_secs_f64(),
    }
}

/// The success table as text.
pub fn table(r: &McReport) -> String {
    let b = &r.bounds_at_level_1;
    let mut s = format!(
        "monte carlo: {} runs per level, {} scenario, seed {}; level 1 = mass ±{:.0}%, inertia ±{:.0}%, tilt ±{}°, anchor ±{} cm, cable offset {} cm\n",
        r.runs_per_level,
        r.scenario,
        r.seed,
        b.mass_frac * 100.0,
        b.inertia_frac * 100.0,
        b.tilt_deg,
        b.anchor_m * 100.0,
        b.cable_offset_m * 100.0
    );
    s += "level  success  ±model err   safe   pos p50/p95 mm   att p50/p95 °   speed p50/p95 mm/s   slide p95 mm   failures\n";
    for l in &r.levels {
        let fails: Vec<String> = l
            .verdicts
            .iter()
            .filter(|(v, _)| *v != Verdict::Ok)
            .map(|(v, n)| {
                format!(
                    "{}:{n}",
                    serde_json::to_value(v)
                        .ok()
                        .and_then(|x| x.as_str().map(str::to_string))
                        .unwrap_or_default()
                )
            })
            .collect();
        s += &format!(
            "{:5.2}  {:6.1}%     {:6.1}% {:5.1}%   {:6.2} / {:6.2}    {:5.2} / {:5.2}   {:7.1} / {:7.1}      {:7.3}     {}\n",
            l.level,
            l.success_rate * 100.0,
            l.within_model_error_rate * 100.0,
            l.safe_rate * 100.0,
            l.position_error_m.p50 * 1e3,
            l.position_error_m.p95 * 1e3,
            l.attitude_error_deg.p50,
            l.attitude_error_deg.p95,
            l.speed_mps.p50 * 1e3,
            l.speed_mps.p95 * 1e3,
            l.slide_m.p95 * 1e3,
            if fails.is_empty() { "-".to_string() } else { fails.join(" ") }
        );
    }
    if r.scenario != "landing" {
        s += "level  takeoff: slide before liftoff p95/max mm   tilt before liftoff p95/max °   hover error p50/p95 mm\n";
        for l in &r.levels {
            s += &format!(
                "{:5.2}           {:7.3} / {:7.3}                      {:5.2} / {:5.2}                  {:6.2} / {:6.2}\n",
                l.level,
                l.slide_before_liftoff_m.p95 * 1e3,
                l.slide_before_liftoff_m.max * 1e3,
                l.tilt_before_liftoff_deg.p95,
                l.tilt_before_liftoff_deg.max,
                l.hover_error_m.p50 * 1e3,
                l.hover_error_m.p95 * 1e3,
            );
        }
    }
    match r.scenario {
        "takeoff" => {
            s += "  takeoff: safe = lifted off without sliding or tipping on the slope (bounds below), \
                  tension kept, tethered hover reached, no abort; success = safe and that hover within \
                  the bounds; ±model err: the hover position bound + the run's |anchor| + |cable| error\n"
        }
        "full" => {
            s += "  full: the landing's verdict (Cond.1-5; safe: Cond.3-5, no abort before the cut), \
                  then the takeoff's (safe: lifted off without sliding or tipping, tension kept, \
                  hover reached, no abort; success: that hover within the bounds)\n"
        }
        _ => {
            s += "  success: Cond.1-5 within the bounds; ±model err: Cond.1 bound + the run's |anchor| + |cable| \
                  error, Cond.2 bound + its |tilt| error; safe: Cond.3-5 and no abort, wherever it touched down; \
                  failures: the first condition each run broke\n"
        }
    }
    let b = &r.success_bounds;
    if r.scenario != "landing" {
        s += &format!(
            "  takeoff bounds: slide {:.1} mm and tilt {:.1}° before liftoff, tension ≥ {:.2} N, hover within {:.0} mm, {:.0} mm/s, {:.1}° of ϑ_A\n",
            b.takeoff_slide_m * 1e3,
            b.takeoff_tilt_deg,
            b.min_tension_n,
            b.hover_position_m * 1e3,
            b.hover_speed_mps * 1e3,
            b.hover_theta_a_deg
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::{AfterMotorsOff, PhaseRecord, Takeoff, Touchdown};

    fn landed(position_error_m: f64, attitude_error_deg: f64) -> Report {
        Report {
            landed: true,
            min_tension_n: 3.0,
            touchdown: Some(Touchdown {
                position_error_m,
                attitude_error_deg,
                speed_mps: 0.02,
                angular_rate_dps: 1.0,
                ..Default::default()
            }),
            after_motors_off: Some(AfterMotorsOff {
                slide_m: 1e-4,
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn bounds_widen_by_the_runs_own_geometry_errors_only() {
        let b = SuccessBounds::nominal_times(2.0);
        let me = ModelError {
            mass_scale: 1.2,
            inertia_scale: 0.7,
            tilt_offset_deg: -3.0,
            anchor_offset_m: [0.03, 0.0, 0.04],
            cable_offset_body_m: [0.0, 0.01, 0.0],
        };
        let w = b.widened_by(&me);
        assert!((w.position_m - (0.02 + 0.05 + 0.01)).abs() < 1e-12);
        assert!((w.attitude_deg - 5.0).abs() < 1e-12);
        assert_eq!((w.speed_mps, w.slide_m), (b.speed_mps, b.slide_m));
        // 7 cm and 4° off: a failure, within this run's model error, and safe.
        let r = landed(0.07, 4.0);
        assert_eq!(verdict(&r, &b), Verdict::Position);
        assert_eq!(verdict(&r, &w), Verdict::Ok);
        assert_eq!(verdict(&r, &b.safe_only()), Verdict::Ok);
        // A slide after the cut is unsafe however the bounds are widened.
        let mut slid = landed(0.001, 0.1);
        slid.after_motors_off.as_mut().unwrap().slide_m = 0.01;
        assert_eq!(verdict(&slid, &b.safe_only()), Verdict::Stay);
    }

    fn took_off() -> Report {
        Report {
            scenario: "takeoff",
            min_tension_n: 3.0,
            takeoff: Some(Takeoff {
                liftoff_time_s: Some(2.1),
                final_position_error_m: 0.003,
                final_speed_mps: 0.002,
                final_angular_rate_dps: 0.5,
                final_theta_a_error_deg: 0.2,
                hovering: true,
                slide_before_liftoff_m: 1e-4,
                tilt_before_liftoff_deg: 0.1,
            }),
            ..Default::default()
        }
    }

    #[test]
    fn a_takeoff_is_unsafe_when_it_slides_tips_loses_the_tension_or_never_hovers() {
        let b = SuccessBounds::nominal_times(2.0);
        let safe = b.safe_only();
        let good = took_off();
        assert_eq!(verdict(&good, &b), Verdict::Ok);
        // The landing criteria are not the takeoff's: no touchdown is fine here.
        assert!(good.touchdown.is_none());
        let with = |f: &dyn Fn(&mut Report)| {
            let mut r = took_off();
            f(&mut r);
            r
        };
        fn tk(r: &mut Report) -> &mut Takeoff {
            r.takeoff.as_mut().unwrap()
        }
        let cases: [(Report, Verdict); 6] = [
            (with(&|r| tk(r).liftoff_time_s = None), Verdict::NoLiftoff),
            (
                with(&|r| tk(r).slide_before_liftoff_m = 0.005),
                Verdict::Slid,
            ),
            (
                with(&|r| tk(r).tilt_before_liftoff_deg = 6.0),
                Verdict::Tipped,
            ),
            (with(&|r| tk(r).hovering = false), Verdict::NoHover),
            (
                with(&|r| r.abort_reason = Some("tether went slack".into())),
                Verdict::NoHover,
            ),
            (with(&|r| r.min_tension_n = 0.1), Verdict::Tension),
        ];
        for (r, v) in &cases {
            assert_eq!(verdict(r, &b), *v, "{:?}", r.takeoff);
            // Unsafe: however far the hover bounds are widened.
            assert_eq!(verdict(r, &safe), *v, "{:?}", r.takeoff);
        }
        // A hover 3 cm off: a failure, safe, and within a 2 cm anchor error.
        let off = with(&|r| tk(r).final_position_error_m = 0.03);
        assert_eq!(verdict(&off, &b), Verdict::Hover);
        assert_eq!(verdict(&off, &safe), Verdict::Ok);
        let me = ModelError {
            anchor_offset_m: [0.02, 0.0, 0.0],
            ..Default::default()
        };
        assert_eq!(verdict(&off, &b.widened_by(&me)), Verdict::Ok);
    }

    #[test]
    fn the_full_maneuver_is_judged_on_its_landing_then_its_takeoff() {
        let b = SuccessBounds::nominal_times(2.0);
        let phase = |name: &str| PhaseRecord {
            name: name.into(),
            ..Default::default()
        };
        let mut r = landed(0.002, 0.2);
        r.scenario = "full";
        r.takeoff = took_off().takeoff;
        r.phases = vec![phase("land"), phase("motors_off"), phase("spin_up")];
        assert_eq!(verdict(&r, &b), Verdict::Ok);
        r.takeoff.as_mut().unwrap().tilt_before_liftoff_deg = 6.0;
        assert_eq!(verdict(&r, &b), Verdict::Tipped);
        // An abort after the cut is the takeoff's, not a missing touchdown.
        r.takeoff.as_mut().unwrap().tilt_before_liftoff_deg = 0.1;
        r.abort_reason = Some("takeoff spline infeasible".into());
        assert_eq!(verdict(&r, &b), Verdict::NoHover);
        // Before the cut it is the landing's.
        r.phases.pop();
        assert_eq!(verdict(&r, &b), Verdict::NoTouchdown);
        // A landing that broke a condition is reported as such.
        let mut far = landed(0.05, 0.2);
        far.scenario = "full";
        far.takeoff = took_off().takeoff;
        assert_eq!(verdict(&far, &b), Verdict::Position);
    }
}
