//! Swing damping on the feet (docs/design.md §4, μ = 0).
//!
//! On a frictionless slope a vehicle resting on its feet is a pendulum: only
//! gravity and the tether act along the surface, so it swings about the point below
//! the anchor at ω² = g sin(tilt) / L (L the in-plane distance to the anchor) and
//! nothing damps it. The creep's lateral velocity at contact (a few mm/s, set by the
//! estimate's velocity error) becomes a swing of a few millimetres.
//!
//! Free motion of a known frequency is far easier to measure than the velocity of a
//! controlled flight: the damper fits y(τ) = c + a cos ωτ + b sin ωτ to the estimated
//! lateral position over `observe_s` (a linear least-squares fit, O(1) per step). If
//! the amplitude exceeds the tolerance it waits for the next centre crossing, where
//! the swing is all velocity, and there tips the vehicle off some of its feet about the
//! downhill axis so the tilted thrust gives the opposite impulse. The impulse is
//! measured while tipped (∫ f/m sin θ dt, θ the estimated tilt against the resting
//! attitude) and the tilt taken back at a share of the velocity change that each
//! pulse's fits before and after teach (most of the impulse comes on the way back);
//! then it observes again. With friction the vehicle does not swing and the fit
//! finds nothing to do.

/// The longest a pulse holds its tilt, s.
const MAX_PULSE_S: f64 = 0.4;
/// Share of the swing's velocity a pulse aims to take out.
const UNDERSHOOT: f64 = 0.8;
/// After a pulse the vehicle is back on its feet this long before the next fit, s.
const RETURN_S: f64 = 0.5;

/// What the damper asks of the attitude on the feet.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SwingCommand {
    /// Rest on the feet (the settle's damping-only attitude loop).
    Rest,
    /// Hold the resting attitude tilted by this angle about the downhill axis x_S
    /// (positive: the thrust pushes toward −y_S), rad, with this thrust, N.
    Tilt { angle_rad: f64, thrust_n: f64 },
    /// Back to the resting attitude under full attitude control, with this thrust.
    Return { thrust_n: f64 },
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum State {
    Observe,
    /// Waiting for the pulse's start time; the velocity change it must give, m/s.
    Wait {
        start_s: f64,
        dv_mps: f64,
    },
    Pulse {
        since_s: f64,
        dv_mps: f64,
        given_mps: f64,
    },
    /// Tilt taken back at `since_s`.
    Return {
        since_s: f64,
    },
    Done,
}

/// What a settle's swing damping did ([`SwingDamper::summary`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SwingSummary {
    pub pulses: u32,
    /// The swing amplitude the first and the last fit found, m (`None`: no fit yet).
    pub first_amplitude_m: Option<f64>,
    pub last_amplitude_m: Option<f64>,
}

/// One fit of the swing, y(t) = c + a cos ω(t − t₀) + b sin ω(t − t₀): its start
/// t₀ and the swing's a, b (the centre c is not needed).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Fit {
    start_s: f64,
    a: f64,
    b: f64,
}

impl Fit {
    fn amplitude_m(&self) -> f64 {
        self.a.hypot(self.b)
    }

    /// ẏ at `t_s`, m/s.
    fn velocity_mps(&self, omega: f64, t_s: f64) -> f64 {
        let (sin, cos) = (omega * (t_s - self.start_s)).sin_cos();
        omega * (self.b * cos - self.a * sin)
    }
}

/// The settings the mission gives the damper.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SwingSettings {
    pub omega_radps: f64,
    pub observe_s: f64,
    pub tolerance_m: f64,
    pub tilt_rad: f64,
    pub max_pulses: u32,
    /// Thrust while tipped (the measured thrust of the flight just before contact,
    /// slightly below it), N, and the believed mass, kg.
    pub thrust_n: f64,
    pub mass_kg: f64,
}

/// Least-squares sums of y against [1, cos ωτ, sin ωτ].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Sums {
    n: f64,
    m: [[f64; 3]; 3],
    r: [f64; 3],
    yy: f64,
}

impl Sums {
    fn add(&mut self, phi: [f64; 3], y: f64) {
        for i in 0..3 {
            for j in 0..3 {
                self.m[i][j] += phi[i] * phi[j];
            }
            self.r[i] += phi[i] * y;
        }
        self.yy += y * y;
        self.n += 1.0;
    }

    /// The fit of a window that began at `start_s` and its rms residual, or `None`
    /// if the fit is singular.
    fn solve(&self, start_s: f64) -> Option<(Fit, f64)> {
        let m = nalgebra::Matrix3::from_fn(|i, j| self.m[i][j]);
        let r = nalgebra::Vector3::from(self.r);
        let x = m.lu().solve(&r)?;
        if !x.iter().all(|v| v.is_finite()) || self.n < 3.0 {
            return None;
        }
        // Σ(y − φᵀx)² = Σy² − 2 xᵀr + xᵀ M x.
        let sse = (self.yy - 2.0 * x.dot(&r) + x.dot(&(m * x))).max(0.0);
        let fit = Fit {
            start_s,
            a: x[1],
            b: x[2],
        };
        Some((fit, (sse / self.n).sqrt()))
    }
}

/// The damper's state over one settle (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SwingDamper {
    set: SwingSettings,
    state: State,
    window_start_s: f64,
    sums: Sums,
    pulses: u32,
    /// The first fit's amplitude, m.
    first_amplitude_m: Option<f64>,
    /// The impulse measured while tipped per velocity change the pulse gave (the
    /// rest comes on the way back), learned from each pulse's fits before and after.
    tipped_per_dv: f64,
    /// The last fit and the last pulse (its centre crossing, the impulse measured
    /// while tipped), to learn `tipped_per_dv`.
    last_fit: Option<Fit>,
    last_pulse: Option<(f64, f64)>,
    /// When the damping ended, mission time.
    done_at_s: Option<f64>,
}

impl SwingDamper {
    pub fn new(set: SwingSettings, t_s: f64) -> Self {
        Self {
            set,
            state: State::Observe,
            window_start_s: t_s,
            sums: Sums::default(),
            pulses: 0,
            first_amplitude_m: None,
            tipped_per_dv: 0.3,
            last_fit: None,
            last_pulse: None,
            done_at_s: None,
        }
    }

    /// The damper has nothing more to do: the cut may come.
    pub fn done(&self) -> bool {
        self.state == State::Done
    }

    /// When the damping ended (`None`: still working), mission time.
    pub fn done_at_s(&self) -> Option<f64> {
        self.done_at_s
    }

    fn finish(&mut self, t_s: f64) -> SwingCommand {
        self.state = State::Done;
        self.done_at_s = Some(t_s);
        SwingCommand::Rest
    }

    /// What the damper did: pulses given, and the swing amplitude its first and last
    /// fits found, m.
    pub fn summary(&self) -> SwingSummary {
        SwingSummary {
            pulses: self.pulses,
            first_amplitude_m: self.first_amplitude_m,
            last_amplitude_m: self.last_fit.map(|f| f.amplitude_m()),
        }
    }

    /// One control step: `y_m` the estimated lateral position along y_S, `tilt_rad`
    /// the estimated tilt about x_S against the resting attitude, `dt_s` the step.
    pub fn step(&mut self, t_s: f64, y_m: f64, tilt_rad: f64, dt_s: f64) -> SwingCommand {
        let set = self.set;
        match self.state {
            State::Done => SwingCommand::Rest,
            State::Observe => {
                let tau = t_s - self.window_start_s;
                if tau < 0.0 {
                    return SwingCommand::Rest;
                }
                let (sin, cos) = (set.omega_radps * tau).sin_cos();
                self.sums.add([1.0, cos, sin], y_m);
                if tau < set.observe_s {
                    return SwingCommand::Rest;
                }
                let Some((fit, rms)) = self.sums.solve(self.window_start_s) else {
                    return self.finish(t_s);
                };
                let w = set.omega_radps;
                // What the last pulse gave: the velocity of this fit against the one
                // before, both at the pulse's centre crossing.
                if let (Some(before), Some((tp, tipped))) = (self.last_fit, self.last_pulse) {
                    let actual = fit.velocity_mps(w, tp) - before.velocity_mps(w, tp);
                    if actual * tipped > 0.0 && actual.abs() > 1e-4 {
                        // Half-way (geometric) to what this pulse showed: one fit's error
                        // does not swing the next pulse far.
                        let seen = (tipped / actual).clamp(0.02, 2.0);
                        self.tipped_per_dv = (self.tipped_per_dv * seen).sqrt();
                    }
                }
                self.last_fit = Some(fit);
                self.last_pulse = None;
                let amp = fit.amplitude_m();
                self.first_amplitude_m.get_or_insert(amp);
                // The first pulse only for a swing the fit explains (a free pendulum, not
                // the estimate's noise or a settling drift); later fits follow it.
                let unexplained = self.pulses == 0 && amp < 3.0 * rms;
                if amp < set.tolerance_m || unexplained || self.pulses >= set.max_pulses {
                    return self.finish(t_s);
                }
                // y − c = A cos(ωτ − ψ); centre crossings where ωτ − ψ = π/2 + kπ.
                let psi = fit.b.atan2(fit.a);
                let lead_s = 0.1;
                let half = std::f64::consts::PI / w;
                let mut tc = (psi + std::f64::consts::FRAC_PI_2) / w;
                while tc < tau + lead_s {
                    tc += half;
                }
                while tc - half >= tau + lead_s {
                    tc -= half;
                }
                let v = fit.velocity_mps(w, self.window_start_s + tc);
                self.state = State::Wait {
                    start_s: self.window_start_s + tc - lead_s,
                    // A little short of the whole swing: an overshoot costs more
                    // than what the next pulse takes out.
                    dv_mps: -UNDERSHOOT * v,
                };
                self.last_pulse = Some((self.window_start_s + tc, 0.0));
                SwingCommand::Rest
            }
            State::Wait { start_s, dv_mps } => {
                if t_s >= start_s {
                    self.pulses += 1;
                    self.state = State::Pulse {
                        since_s: t_s,
                        dv_mps,
                        given_mps: 0.0,
                    };
                    return self.step(t_s, y_m, tilt_rad, 0.0);
                }
                SwingCommand::Rest
            }
            State::Pulse {
                since_s: pulse_s,
                dv_mps,
                given_mps,
            } => {
                // A tilt θ about x_S turns the thrust toward −y_S: dv = −f/m sin θ dt.
                let given = given_mps - set.thrust_n / set.mass_kg * tilt_rad.sin() * dt_s;
                // Most of the impulse comes while tipped; the way back gives the rest.
                // A vehicle that does not tip (held by friction, or a weak torque) is
                // taken back after MAX_PULSE_S.
                if given * dv_mps.signum() >= self.tipped_per_dv * dv_mps.abs()
                    || t_s - pulse_s >= MAX_PULSE_S
                {
                    if let Some((_, tipped)) = self.last_pulse.as_mut() {
                        *tipped = given;
                    }
                    self.state = State::Return { since_s: t_s };
                    return SwingCommand::Return {
                        thrust_n: set.thrust_n,
                    };
                }
                self.state = State::Pulse {
                    since_s: pulse_s,
                    dv_mps,
                    given_mps: given,
                };
                SwingCommand::Tilt {
                    angle_rad: -dv_mps.signum() * set.tilt_rad,
                    thrust_n: set.thrust_n,
                }
            }
            State::Return { since_s } => {
                if t_s - since_s >= RETURN_S {
                    self.state = State::Observe;
                    self.window_start_s = t_s;
                    self.sums = Sums::default();
                    return SwingCommand::Rest;
                }
                SwingCommand::Return {
                    thrust_n: set.thrust_n,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> SwingSettings {
        SwingSettings {
            omega_radps: 2.2,
            observe_s: 1.6,
            tolerance_m: 2.5e-4,
            tilt_rad: 2f64.to_radians(),
            max_pulses: 4,
            thrust_n: 6.0,
            mass_kg: 1.0,
        }
    }

    #[test]
    fn a_still_vehicle_needs_no_pulse() {
        let mut d = SwingDamper::new(settings(), 0.0);
        let mut t = 0.0;
        while !d.done() {
            assert_eq!(
                d.step(t, 0.003 + 1e-5 * (t * 37.0).sin(), 0.0, 0.002),
                SwingCommand::Rest
            );
            t += 0.002;
            assert!(t < 2.0);
        }
        assert_eq!(d.pulses, 0);
        assert!(d.summary().last_amplitude_m.unwrap() < 1e-4);
    }

    #[test]
    fn a_swing_is_fitted_and_opposed_at_its_centre_crossing() {
        let set = settings();
        let mut d = SwingDamper::new(set, 0.0);
        let (amp, w) = (2e-3, set.omega_radps);
        let y = |t: f64| 0.01 + amp * (w * t + 0.4).cos();
        let mut t = 0.0;
        let cmd = loop {
            let c = d.step(t, y(t), 0.0, 0.002);
            if c != SwingCommand::Rest {
                break c;
            }
            t += 0.002;
            assert!(t < 4.0, "no pulse");
        };
        assert!((d.summary().last_amplitude_m.unwrap() - amp).abs() < 1e-5);
        // The pulse starts 0.1 s before the centre crossing, against the velocity there.
        let v_cross = -amp * w * (w * (t + 0.1) + 0.4).sin();
        assert!(
            ((w * (t + 0.1) + 0.4).cos()).abs() < 0.02,
            "not at a crossing"
        );
        match cmd {
            SwingCommand::Tilt { angle_rad, .. } => {
                // Positive tilt pushes toward −y: opposes a positive velocity.
                assert_eq!(angle_rad.signum(), v_cross.signum());
            }
            other => panic!("{other:?}"),
        }
    }
}
