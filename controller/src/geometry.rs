//! Online estimates of the landing geometry from the state estimate (docs/design.md §4):
//! - [`AnchorFit`]: the anchor from taut flight, a least-squares sphere fit of the
//!   vehicle's positions with the known cable length as radius (the hover's survey
//!   excursion in φ and δ makes both tangent directions observable);
//! - [`tilt_from_anchor`]: the slope tilt the fitted anchor implies. The anchor sits
//!   h_A above the surface and the landing point p*_L on it (eq. 13), so the two
//!   points fix the slope along the downhill line; the azimuth stays as believed.
//!
//! A body-fixed cable offset c is fitted as part of the anchor (the centre is
//! p_A − R c for the survey's nearly constant attitude R): that is where the
//! vehicle's centre of mass actually swings about.

use crate::analysis::analyze;
use incline_runtime::model::{SlopeParams, TetherParams, VehicleParams};
use nalgebra::{Matrix3, Vector3};

/// Positions kept for the fit (the slow ones of the survey).
pub const FIT_CAPACITY: usize = 2560;

/// Positions of taut flight and the sphere fit of their centre.
#[derive(Debug, Clone)]
pub struct AnchorFit {
    points: Vec<Vector3<f64>>,
}

impl Default for AnchorFit {
    fn default() -> Self {
        Self {
            points: Vec::with_capacity(FIT_CAPACITY),
        }
    }
}

impl AnchorFit {
    /// Adds one position (ignored once full: the fit needs no more).
    pub fn push(&mut self, pos_world_m: Vector3<f64>) {
        if self.points.len() < FIT_CAPACITY && pos_world_m.iter().all(|v| v.is_finite()) {
            self.points.push(pos_world_m);
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn clear(&mut self) {
        self.points.clear();
    }

    /// The centre p_A minimising Σ(|p_i − p_A| − l)² + |p_A − prior|²·w, with w the
    /// weight of one point's squared metre times (noise/prior σ)²: Gauss–Newton from
    /// the prior. `None` when there are too few points, the normal equations are
    /// singular or the result is not finite.
    pub fn fit(
        &self,
        length_m: f64,
        prior: &Vector3<f64>,
        prior_sigma_m: f64,
        noise_sigma_m: f64,
    ) -> Option<Vector3<f64>> {
        if self.points.len() < 8 {
            return None;
        }
        let w = if prior_sigma_m > 0.0 {
            (noise_sigma_m / prior_sigma_m).powi(2)
        } else {
            1e6
        };
        let mut a = *prior;
        for _ in 0..8 {
            // Residuals r_i = |p_i − a| − l, ∂r_i/∂a = −u_i.
            let mut h = Matrix3::identity() * w;
            let mut g = (a - prior) * w;
            for p in &self.points {
                let v = p - a;
                let rho = v.norm();
                if rho < 1e-6 {
                    continue;
                }
                let u = v / rho;
                let r = rho - length_m;
                h += u * u.transpose();
                g -= u * r;
            }
            let step = h.try_inverse()? * g;
            a -= step;
            if !a.iter().all(|v| v.is_finite()) {
                return None;
            }
            if step.norm() < 1e-7 {
                break;
            }
        }
        Some(a)
    }
}

/// The tilt (degrees) whose eq.-13 anchor for `landing_point` comes closest to
/// `anchor_world_m` (the believed azimuth, vehicle and tether), searched within
/// `slope.tilt_deg ± range_deg` (and 0..=75°). Gauss–Newton on the one angle.
pub fn tilt_from_anchor(
    vehicle: &VehicleParams,
    slope: &SlopeParams,
    tether: &TetherParams,
    landing_point_world_m: &Vector3<f64>,
    anchor_world_m: &Vector3<f64>,
    range_deg: f64,
) -> Option<f64> {
    let lo = (slope.tilt_deg - range_deg).max(0.0);
    let hi = (slope.tilt_deg + range_deg).min(75.0);
    let anchor_at = |tilt_deg: f64| {
        let s = SlopeParams {
            tilt_deg,
            ..slope.clone()
        };
        analyze(vehicle, &s, tether, *landing_point_world_m)
            .ok()
            .map(|a| a.anchor_world_m)
    };
    let mut t = slope.tilt_deg.clamp(lo, hi);
    let h = 1e-3;
    for _ in 0..10 {
        let a0 = anchor_at(t)?;
        let da = (anchor_at(t + h)? - anchor_at(t - h)?) / (2.0 * h);
        let n2 = da.norm_squared();
        if n2 < 1e-18 {
            return None;
        }
        let step = (a0 - anchor_world_m).dot(&da) / n2;
        t = (t - step).clamp(lo, hi);
        if step.abs() < 1e-6 {
            break;
        }
    }
    t.is_finite().then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use incline_runtime::model::link_dir_anchor;

    #[test]
    fn the_survey_points_give_back_the_anchor_and_the_tilt() {
        let v = VehicleParams::default();
        let t = TetherParams::default();
        let p_l = Vector3::new(0.1, -0.2, 0.0);
        let truth = SlopeParams {
            tilt_deg: 32.4,
            azimuth_deg: 120.0,
            ..SlopeParams::default()
        };
        let a = analyze(&v, &truth, &t, p_l).unwrap();
        // Survey around φ = 35°, δ = 0 by ±3°, with 0.5 mm of deterministic noise.
        let mut fit = AnchorFit::default();
        for i in 0..400 {
            let s = i as f64 * 0.05;
            let (phi, delta) = (
                35f64.to_radians() + 3f64.to_radians() * s.sin(),
                3f64.to_radians() * (1.7 * s).sin(),
            );
            let d = a.frames.world_from_anchor * link_dir_anchor(phi, delta);
            let noise = 5e-4 * Vector3::new((7.0 * s).sin(), (11.0 * s).cos(), (13.0 * s).sin());
            fit.push(a.anchor_world_m + t.length_m * d + noise);
        }
        // The belief: 2 cm off per axis and 3° less tilt.
        let prior = a.anchor_world_m + Vector3::new(0.02, -0.02, 0.02);
        let got = fit.fit(t.length_m, &prior, 0.02, 1e-3).unwrap();
        assert!(
            (got - a.anchor_world_m).norm() < 2e-3,
            "anchor off by {} mm",
            (got - a.anchor_world_m).norm() * 1e3
        );
        let believed = SlopeParams {
            tilt_deg: 29.4,
            ..truth.clone()
        };
        let tilt = tilt_from_anchor(&v, &believed, &t, &p_l, &got, 9.0).unwrap();
        assert!((tilt - 32.4).abs() < 0.2, "tilt {tilt}");
        // Too few points: no fit.
        let mut few = AnchorFit::default();
        few.push(a.anchor_world_m);
        assert!(few.fit(t.length_m, &prior, 0.02, 1e-3).is_none());
    }
}
