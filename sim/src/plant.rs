//! The tethered quadrotor plant (docs/design.md §2): a rigid body with four lagged rotors, a
//! unilateral stiff-damped tether, and lander contact with a slope plane with
//! Coulomb friction (stick-slip through a tangential spring per foot).
//!
//! Integration: semi-implicit (symplectic) Euler with the rotation updated through
//! the exponential map, at a fixed step well below the stiffest mode's period.
//! Springs are damped, so the total energy never grows (tested).

use incline_runtime::model::{SlopeFrames, SlopeParams, TetherParams, VehicleParams, GRAVITY_MPS2};
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Stiffness and damping of the compliant parts and the physics step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhysicsParams {
    /// Physics step, s (1e-5..=1e-3). The default 5e-4 (2 kHz) resolves the stiffest
    /// mode, the four feet's normal and friction springs against roll or pitch
    /// (k a² + k h² over J: ≈ 620 rad/s, damping ≈ 1160 1/s), with ω dt ≈ 0.31 and
    /// c dt ≈ 0.58 (semi-implicit Euler is stable below 2); the tether (224 rad/s) and
    /// the feet against translation (283 rad/s) are slower.
    pub dt_s: f64,
    /// Tether axial stiffness, N/m (> 0). 5e4 stretches 0.1 mm under 5 N.
    pub tether_stiffness_npm: f64,
    /// Tether axial damping, N s/m (>= 0).
    pub tether_damping_nspm: f64,
    /// Normal stiffness of one lander foot, N/m (> 0).
    pub contact_stiffness_npm: f64,
    /// Normal damping of one foot, N s/m (>= 0).
    pub contact_damping_nspm: f64,
    /// Tangential (stiction) stiffness of one foot, N/m (> 0).
    pub friction_stiffness_npm: f64,
    /// Tangential damping of one foot, N s/m (>= 0).
    pub friction_damping_nspm: f64,
    /// Ground effect on (see [`ground_effect_gain`]): each rotor's thrust grows as
    /// its hub nears the slope plane.
    pub ground_effect: bool,
    /// Rotor radius of the ground-effect model, m (0.01..=1; 0.127 is a 10-inch
    /// propeller).
    pub rotor_radius_m: f64,
}

/// Cheeseman–Bennett ground effect (Cheeseman & Bennett, "The effect of the ground
/// on a helicopter rotor in forward flight", ARC R&M 3021, 1955), hovering form:
/// `T_IGE / T_OGE = 1 / (1 − (R / 4z)²)` for a rotor of radius `R` whose hub is `z`
/// from the ground plane (along its normal). The model's pole at z = R/4 lies
/// outside its range of validity, so z is held at R/2 or more (gain ≤ 4/3).
/// 10-inch rotor (R = 0.127 m) 0.2 m above the slope: +2.6 %.
pub fn ground_effect_gain(rotor_radius_m: f64, height_m: f64) -> f64 {
    let z = height_m.max(0.5 * rotor_radius_m);
    let k = rotor_radius_m / (4.0 * z);
    1.0 / (1.0 - k * k)
}

/// The unit quaternion of the rotation vector `v` (axis · angle, rad), as
/// `UnitQuaternion::from_scaled_axis`: `[cos(θ/2), sin(θ/2) v/θ]`. Below
/// |v| = 1e-2 (one physics step of any rate under 40 rad/s) both halves come from
/// their Taylor series in x = θ/2 through x⁶, whose first dropped terms
/// (x⁸/8! and x⁸/9!, < 1e-23) lie far below the last bit; no square root, no sincos.
pub fn exp_rotation(v: &Vector3<f64>) -> UnitQuaternion<f64> {
    let theta2 = v.norm_squared();
    if theta2 < 1e-4 {
        let x2 = 0.25 * theta2;
        // cos x = 1 − x²/2 + x⁴/24 − x⁶/720.
        // (The divisions by the constants as products with their reciprocals.)
        let c = 1.0 - 0.5 * x2 * (1.0 - x2 * (1.0 / 12.0) * (1.0 - x2 * (1.0 / 30.0)));
        // sin x / x = 1 − x²/6 + x⁴/120 − x⁶/5040; the vector part is (sin x / x) · v/2.
        let s =
            0.5 * (1.0 - x2 * (1.0 / 6.0) * (1.0 - x2 * (1.0 / 20.0) * (1.0 - x2 * (1.0 / 42.0))));
        UnitQuaternion::new_unchecked(Quaternion::new(c, s * v.x, s * v.y, s * v.z))
    } else {
        UnitQuaternion::from_scaled_axis(*v)
    }
}

/// The product `a · b` of two unit quaternions written out (16 products), as
/// nalgebra's `a * b`.
#[inline]
fn hamilton(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let (a, b) = (a.quaternion(), b.quaternion());
    let (aw, ax, ay, az) = (a.w, a.i, a.j, a.k);
    let (bw, bx, by, bz) = (b.w, b.i, b.j, b.k);
    UnitQuaternion::new_unchecked(Quaternion::new(
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ))
}

impl Default for PhysicsParams {
    fn default() -> Self {
        Self {
            dt_s: 5e-4,
            tether_stiffness_npm: 5.0e4,
            tether_damping_nspm: 150.0,
            contact_stiffness_npm: 2.0e4,
            contact_damping_nspm: 60.0,
            friction_stiffness_npm: 2.0e4,
            friction_damping_nspm: 60.0,
            ground_effect: false,
            rotor_radius_m: 0.127,
        }
    }
}

/// Everything the plant needs: the true vehicle, slope and tether, and where the
/// anchor and the slope plane are.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantParams {
    pub vehicle: VehicleParams,
    pub slope: SlopeParams,
    pub tether: TetherParams,
    pub physics: PhysicsParams,
    pub anchor_world_m: Vector3<f64>,
    /// A point of the slope plane (the landing point), m.
    pub plane_point_world_m: Vector3<f64>,
    /// Whether the tether is hooked to the anchor.
    pub tethered: bool,
}

/// The plant's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantState {
    pub pos_world_m: Vector3<f64>,
    pub vel_world_mps: Vector3<f64>,
    pub world_from_body: UnitQuaternion<f64>,
    pub rate_body_radps: Vector3<f64>,
    pub rotor_speed_radps: [f64; 4],
    /// Stiction anchor of each foot on the plane (None: foot not in contact).
    stick_world_m: [Option<Vector3<f64>>; 4],
}

impl PlantState {
    pub fn at_rest(
        pos_world_m: Vector3<f64>,
        world_from_body: UnitQuaternion<f64>,
        rotor_speed_radps: [f64; 4],
    ) -> Self {
        Self {
            pos_world_m,
            vel_world_mps: Vector3::zeros(),
            world_from_body,
            rate_body_radps: Vector3::zeros(),
            rotor_speed_radps,
            stick_world_m: [None; 4],
        }
    }
}

/// Forces of one evaluation, for reports and sensors.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantForces {
    /// p̈ (world), m/s².
    pub accel_world_mps2: Vector3<f64>,
    /// ω̇ (body), rad/s².
    pub ang_accel_body_radps2: Vector3<f64>,
    pub tension_n: f64,
    pub thrust_n: f64,
    pub normal_force_n: f64,
    pub friction_force_n: f64,
    /// Number of feet in contact.
    pub contacts: u8,
}

/// A rotor command held for `fraction` of one physics step ([`Plant::step_segments`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotorSegment {
    pub rotor_cmd_radps: [f64; 4],
    pub armed: bool,
    pub fraction: f64,
}

/// The tethered plant.
#[derive(Debug, Clone)]
pub struct Plant {
    p: PlantParams,
    frames: SlopeFrames,
    /// The slope plane's normal z_S, world frame (kept: read at every evaluation).
    plane_normal_world: Vector3<f64>,
    inertia: Matrix3<f64>,
    /// Diagonals of the (diagonal) inertia and of its inverse.
    inertia_diag: Vector3<f64>,
    inertia_inv_diag: Vector3<f64>,
    /// 1 / m, 1/kg.
    inv_mass: f64,
    rotors_body_m: [Vector3<f64>; 4],
    /// Torque about the body origin per newton of each rotor's thrust:
    /// `[−y_i, x_i, spin_i · drag_ratio]`.
    rotor_torque_per_n: [Vector3<f64>; 4],
    feet_body_m: [Vector3<f64>; 4],
    /// The tether attachment, body frame, m, and whether it is the body origin (the
    /// default: then the cable exerts no torque and the general terms are skipped).
    tether_attach_body_m: Vector3<f64>,
    tether_at_origin: bool,
    /// Farthest foot from the body origin, m, with a margin far above rounding: a
    /// body origin higher than this above the plane has every foot clear of it.
    feet_reach_m: f64,
    max_speed_radps: f64,
    /// Rotor lag factor per physics step, 1 − exp(−dt/τ).
    rotor_alpha: f64,
    pub state: PlantState,
    last: PlantForces,
    /// Capture radius of the hanging hook while not yet tethered, m.
    hook_capture_m: Option<f64>,
    hooked: bool,
}

impl Plant {
    pub fn new(params: PlantParams, state: PlantState) -> Self {
        let frames = SlopeFrames::from_params(&params.slope);
        let inertia = params.vehicle.inertia();
        let rotors_body_m = params.vehicle.rotor_positions_body_m();
        let feet_body_m = params.vehicle.lander_positions_body_m();
        let drag = params.vehicle.drag_ratio_m;
        Self {
            plane_normal_world: frames.z_s(),
            frames,
            inertia,
            inertia_diag: inertia.diagonal(),
            inertia_inv_diag: inertia
                .try_inverse()
                .unwrap_or_else(Matrix3::identity)
                .diagonal(),
            inv_mass: 1.0 / params.vehicle.mass_kg,
            rotor_torque_per_n: std::array::from_fn(|i| {
                let r = &rotors_body_m[i];
                Vector3::new(-r.y, r.x, VehicleParams::ROTOR_SPIN[i] * drag)
            }),
            rotors_body_m,
            tether_attach_body_m: Vector3::from(params.vehicle.tether_attach_body_m),
            tether_at_origin: Vector3::from(params.vehicle.tether_attach_body_m)
                == Vector3::zeros(),
            feet_reach_m: feet_body_m.iter().map(|f| f.norm()).fold(0.0, f64::max) + 1e-6,
            feet_body_m,
            max_speed_radps: params.vehicle.max_speed_radps(),
            // First-order rotor lag, exact for a constant command over the step.
            rotor_alpha: if params.vehicle.motor_time_constant_s > 0.0 {
                1.0 - (-params.physics.dt_s / params.vehicle.motor_time_constant_s).exp()
            } else {
                1.0
            },
            p: params,
            state,
            last: PlantForces::default(),
            hook_capture_m: None,
            hooked: false,
        }
    }

    pub fn params(&self) -> &PlantParams {
        &self.p
    }
    pub fn frames(&self) -> &SlopeFrames {
        &self.frames
    }
    /// Forces of the last step.
    pub fn forces(&self) -> &PlantForces {
        &self.last
    }
    pub fn set_tethered(&mut self, tethered: bool) {
        self.p.tethered = tethered;
    }

    /// Untethered, with the cable hanging l below the attachment point and a hook at
    /// its end: the tether attaches when the hanging cable is swept across the
    /// anchor bar (a horizontal line through the anchor along y_S), i.e. within
    /// `capture_radius_m` of it horizontally with the hook below it and the
    /// attachment above it; the cable then slides over the bar until the hook holds,
    /// l from the bar (a vehicle lower than l above it hangs on a slack cable).
    pub fn arm_hook(&mut self, capture_radius_m: f64) {
        self.p.tethered = false;
        self.hooked = false;
        self.hook_capture_m = Some(capture_radius_m);
    }

    /// Whether the hook has caught the anchor cable.
    pub fn hooked(&self) -> bool {
        self.hooked
    }

    /// Where the hanging hook is (cable slack and vertical), world frame, m.
    pub fn hook_world_m(&self) -> Vector3<f64> {
        let att = self.state.pos_world_m
            + self.state.world_from_body * Vector3::from(self.p.vehicle.tether_attach_body_m);
        att - self.p.tether.length_m * Vector3::z()
    }

    fn try_hook(&mut self) {
        if let Some(radius) = self.hook_capture_m {
            let rel = self.hook_world_m() - self.p.anchor_world_m;
            let along = self.frames.y_s();
            let across = rel - rel.dot(&along) * along;
            let below_m = -across.z;
            let horizontal_m = across.xy().norm();
            if horizontal_m < radius && (0.0..=self.p.tether.length_m).contains(&below_m) {
                self.p.tethered = true;
                self.hooked = true;
                self.hook_capture_m = None;
            }
        }
    }

    /// Where the feet are, world frame.
    pub fn feet_world_m(&self) -> [Vector3<f64>; 4] {
        let r = self.state.world_from_body;
        let p = self.state.pos_world_m;
        self.feet_body_m.map(|f| p + r * f)
    }

    /// Net force and torque at the current state (does not change it).
    pub fn evaluate(&self, state: &PlantState) -> (PlantForces, [Option<Vector3<f64>>; 4]) {
        let mut sticks = [None; 4];
        let forces = self.evaluate_into(state, &mut sticks);
        (forces, sticks)
    }

    /// [`Plant::evaluate`]; the feet's new stiction anchors go to `sticks`, which the
    /// caller passes all `None` (every foot clear of the plane leaves it so). Inlined
    /// into the step so that the forces and anchors are built where they are kept.
    #[inline(always)]
    fn evaluate_into(
        &self,
        state: &PlantState,
        sticks: &mut [Option<Vector3<f64>>; 4],
    ) -> PlantForces {
        let v = &self.p.vehicle;
        let ph = &self.p.physics;
        let r = state.world_from_body.to_rotation_matrix();
        let rm = r.matrix();
        let z_r: Vector3<f64> = rm.column(2).into();
        let w = &state.rate_body_radps;

        // Rotors: thrust −f z_R at each rotor, drag torque about z_R.
        let mut thrust = 0.0;
        let mut torque_body = Vector3::zeros();
        let n = self.plane_normal_world;
        // Height of the body origin above the slope plane (the ground effect and the
        // contact test use it).
        let height0 = n.dot(&(state.pos_world_m - self.p.plane_point_world_m));
        // A body origin farther above the plane than its farthest foot reaches has
        // every foot clear of it (and the contact terms are skipped).
        let near_plane = height0 <= self.feet_reach_m;
        // The plane normal in the body frame, for the ground effect and the feet's
        // heights (a foot's height is height0 + n_body · b: one dot product each).
        let n_body = if ph.ground_effect || near_plane {
            rm.tr_mul(&n)
        } else {
            Vector3::zeros()
        };
        for i in 0..4 {
            let mut f = v.thrust_coeff * state.rotor_speed_radps[i] * state.rotor_speed_radps[i];
            if ph.ground_effect {
                let hub_height = height0 + n_body.dot(&self.rotors_body_m[i]);
                f *= ground_effect_gain(ph.rotor_radius_m, hub_height);
            }
            thrust += f;
            torque_body += self.rotor_torque_per_n[i] * f;
        }
        let mut force = -v.mass_kg * GRAVITY_MPS2 * Vector3::z() - thrust * z_r;

        // Tether: unilateral spring-damper along d from the anchor.
        let mut tension = 0.0;
        if self.p.tethered {
            // Attached at the body origin (the default): the attachment moves with
            // the origin and the cable exerts no torque (the general terms add zeros).
            let att_body = self.tether_attach_body_m;
            let at_origin = self.tether_at_origin;
            let att = if at_origin {
                state.pos_world_m
            } else {
                state.pos_world_m + rm * att_body
            };
            let rel = att - self.p.anchor_world_m;
            let dist = rel.norm();
            if dist > self.p.tether.length_m && dist > 1e-9 {
                let d = rel * (1.0 / dist);
                let att_vel = if at_origin {
                    state.vel_world_mps
                } else {
                    state.vel_world_mps + rm * w.cross(&att_body)
                };
                let f = ph.tether_stiffness_npm * (dist - self.p.tether.length_m)
                    + ph.tether_damping_nspm * d.dot(&att_vel);
                if f > 0.0 {
                    tension = f;
                    force -= f * d;
                    if !at_origin {
                        torque_body += att_body.cross(&rm.tr_mul(&(-f * d)));
                    }
                }
            }
        }

        // Contact: each foot below the plane pushes back along n_S; friction through
        // a stiction spring capped by the Coulomb cone. A body origin farther above
        // the plane than its farthest foot reaches has every foot clear (pen > 0).
        let mut normal_total = 0.0;
        let mut friction_total = 0.0;
        let mut contacts = 0u8;
        // Each foot's height above the plane, n · (p + R b − plane point) (all clear
        // when the body origin is out of reach).
        let pens = if near_plane {
            self.feet_body_m.map(|fb| height0 + n_body.dot(&fb))
        } else {
            [f64::INFINITY; 4]
        };
        if pens.iter().any(|&pen| pen < 0.0) {
            let adhesion_per_foot = self.p.slope.adhesion_n / 4.0;
            // In the world frame: a foot's velocity is v + (R ω) × (R b) and the feet's
            // torque is Rᵀ Σ (R b) × f, one rotation each for all the feet.
            let w_world = rm * w;
            let mut torque_world = Vector3::zeros();
            for (((fb, stick_slot), old_stick), &pen) in self
                .feet_body_m
                .iter()
                .zip(sticks.iter_mut())
                .zip(&state.stick_world_m)
                .zip(&pens)
            {
                if pen >= 0.0 {
                    continue;
                }
                let arm = rm * fb;
                let foot = state.pos_world_m + arm;
                let foot_vel = state.vel_world_mps + w_world.cross(&arm);
                let vn = n.dot(&foot_vel);
                let fn_ = (-ph.contact_stiffness_npm * pen - ph.contact_damping_nspm * vn)
                    .max(adhesion_per_foot);
                let on_plane = foot - pen * n;
                let stick = old_stick.unwrap_or(on_plane);
                let vt = foot_vel - vn * n;
                let mut ft =
                    -ph.friction_stiffness_npm * (on_plane - stick) - ph.friction_damping_nspm * vt;
                let cap = self.p.slope.friction * fn_.max(0.0);
                let mut ft_norm = ft.norm();
                let new_stick = if ft_norm > cap {
                    // Sliding: the force sits on the cone; drag the stiction point along.
                    ft = if ft_norm > 0.0 {
                        ft * (cap / ft_norm)
                    } else {
                        ft
                    };
                    ft_norm = ft.norm();
                    // ft = −k (on_plane − stick) − c v_t  ⇒  stick = on_plane + (ft + c v_t)/k.
                    on_plane + (ft + ph.friction_damping_nspm * vt) / ph.friction_stiffness_npm
                } else {
                    stick
                };
                *stick_slot = Some(new_stick);
                let f_foot = fn_ * n + ft;
                force += f_foot;
                torque_world += arm.cross(&f_foot);
                normal_total += fn_;
                friction_total += ft_norm;
                contacts += 1;
            }
            if contacts > 0 {
                torque_body += rm.tr_mul(&torque_world);
            }
        }

        let accel = force * self.inv_mass;
        // The inertia is diagonal (VehicleParams::inertia_kgm2): component products.
        let ang_accel = self
            .inertia_inv_diag
            .component_mul(&(self.inertia_diag.component_mul(w).cross(w) + torque_body));
        PlantForces {
            accel_world_mps2: accel,
            ang_accel_body_radps2: ang_accel,
            tension_n: tension,
            thrust_n: thrust,
            normal_force_n: normal_total,
            friction_force_n: friction_total,
            contacts,
        }
    }

    /// Advances one physics step with the rotor speed command (rad/s) applied by the
    /// ESCs; `armed = false` stops the rotors.
    pub fn step(&mut self, rotor_cmd_radps: &[f64; 4], armed: bool) {
        self.step_body();
        let alpha = self.rotor_alpha;
        self.lag_rotors(rotor_cmd_radps, armed, alpha);
    }

    /// One physics step during which the command changes: `segments` in time order,
    /// each held for its `fraction` of the step (the fractions sum to 1). The rotor
    /// lag is integrated exactly over each constant piece (`ω ← c + (ω − c)·e^{−f·dt/τ}`),
    /// so a command applied at its arrival instant is not quantised to the step
    /// (docs/design.md §5). One segment of fraction 1 is [`Plant::step`].
    pub fn step_segments(&mut self, segments: &[RotorSegment]) {
        self.step_body();
        let (dt, tau) = (self.p.physics.dt_s, self.p.vehicle.motor_time_constant_s);
        for seg in segments {
            let f = seg.fraction.clamp(0.0, 1.0);
            let alpha = if f >= 1.0 {
                self.rotor_alpha
            } else if tau > 0.0 {
                -(-f * dt / tau).exp_m1()
            } else if f > 0.0 {
                1.0
            } else {
                0.0
            };
            self.lag_rotors(&seg.rotor_cmd_radps, seg.armed, alpha);
        }
    }

    /// The rigid body, tether and contacts over one step at the rotor speeds now.
    fn step_body(&mut self) {
        self.try_hook();
        let dt = self.p.physics.dt_s;
        let mut sticks = [None; 4];
        let forces = self.evaluate_into(&self.state, &mut sticks);
        let s = &mut self.state;
        s.vel_world_mps += forces.accel_world_mps2 * dt;
        s.pos_world_m += s.vel_world_mps * dt;
        s.rate_body_radps += forces.ang_accel_body_radps2 * dt;
        s.world_from_body = hamilton(&s.world_from_body, &exp_rotation(&(s.rate_body_radps * dt)));
        s.world_from_body.renormalize_fast();
        s.stick_world_m = sticks;
        self.last = forces;
    }

    /// The first-order rotor lag toward the clamped command with factor `alpha`.
    #[inline]
    fn lag_rotors(&mut self, rotor_cmd_radps: &[f64; 4], armed: bool, alpha: f64) {
        let idle = self.p.vehicle.idle_speed_radps;
        for (speed, &cmd) in self.state.rotor_speed_radps.iter_mut().zip(rotor_cmd_radps) {
            let target = if armed {
                let c = if cmd.is_finite() { cmd } else { 0.0 };
                c.clamp(idle, self.max_speed_radps)
            } else {
                0.0
            };
            *speed += alpha * (target - *speed);
        }
    }

    /// Kinetic plus gravitational plus elastic (tether, contact normal) energy, J.
    pub fn energy_j(&self) -> f64 {
        let v = &self.p.vehicle;
        let s = &self.state;
        let ph = &self.p.physics;
        let kin = 0.5 * v.mass_kg * s.vel_world_mps.norm_squared()
            + 0.5 * s.rate_body_radps.dot(&(self.inertia * s.rate_body_radps));
        let pot = v.mass_kg * GRAVITY_MPS2 * s.pos_world_m.z;
        let mut elastic = 0.0;
        if self.p.tethered {
            let att = s.pos_world_m + s.world_from_body * Vector3::from(v.tether_attach_body_m);
            let stretch = (att - self.p.anchor_world_m).norm() - self.p.tether.length_m;
            if stretch > 0.0 {
                elastic += 0.5 * ph.tether_stiffness_npm * stretch * stretch;
            }
        }
        let n = self.frames.z_s();
        for (foot, stick) in self.feet_world_m().iter().zip(&s.stick_world_m) {
            let pen = n.dot(&(foot - self.p.plane_point_world_m));
            if pen < 0.0 {
                elastic += 0.5 * ph.contact_stiffness_npm * pen * pen;
                if let Some(stick) = stick {
                    let on_plane = foot - pen * n;
                    elastic += 0.5 * ph.friction_stiffness_npm * (on_plane - stick).norm_squared();
                }
            }
        }
        kin + pot + elastic
    }

    /// Rotation matrix world_from_body.
    pub fn attitude(&self) -> Rotation3<f64> {
        self.state.world_from_body.to_rotation_matrix()
    }
}

use incline_runtime::model::{check_positive, check_range, ParamError};

impl PhysicsParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("dt_s", self.dt_s, 1e-5, 1e-3)?;
        check_positive("tether_stiffness_npm", self.tether_stiffness_npm)?;
        check_range("tether_damping_nspm", self.tether_damping_nspm, 0.0, 1e5)?;
        check_positive("contact_stiffness_npm", self.contact_stiffness_npm)?;
        check_range("contact_damping_nspm", self.contact_damping_nspm, 0.0, 1e5)?;
        check_positive("friction_stiffness_npm", self.friction_stiffness_npm)?;
        check_range(
            "friction_damping_nspm",
            self.friction_damping_nspm,
            0.0,
            1e5,
        )?;
        check_range("rotor_radius_m", self.rotor_radius_m, 0.01, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use incline_runtime::model::{SlopeParams, TetherParams};

    #[test]
    fn exp_rotation_is_the_exponential_map_to_the_last_bits() {
        // Around the series' threshold |v| = 1e-2 and far from it, on several axes.
        let axes = [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.3, -0.9, 0.2),
            Vector3::new(-0.5, 0.5, 0.7),
        ];
        for axis in axes {
            let axis = axis.normalize();
            for angle in [
                0.0, 1e-9, 1e-6, 2.5e-4, 1e-3, 5e-3, 9.999e-3, 1.0001e-2, 0.1, 2.0,
            ] {
                let v = axis * angle;
                let got = exp_rotation(&v);
                let want = UnitQuaternion::from_scaled_axis(v);
                let diff = (got.coords - want.coords).abs().max();
                assert!(diff <= 4.0 * f64::EPSILON, "|v| = {angle}: {diff:e}");
                assert!((got.norm() - 1.0).abs() <= 4.0 * f64::EPSILON);
            }
        }
    }

    #[test]
    fn the_written_out_product_is_the_quaternion_product() {
        let a = UnitQuaternion::from_euler_angles(0.3, -1.2, 2.9);
        let b = UnitQuaternion::from_scaled_axis(Vector3::new(1e-3, -4e-4, 2e-4));
        let diff = (hamilton(&a, &b).coords - (a * b).coords).abs().max();
        assert!(diff <= 4.0 * f64::EPSILON, "{diff:e}");
    }

    fn plant_at(pos: Vector3<f64>, att: UnitQuaternion<f64>, tilt_deg: f64) -> Plant {
        let vehicle = VehicleParams::default();
        let params = PlantParams {
            vehicle,
            slope: SlopeParams {
                tilt_deg,
                azimuth_deg: 30.0,
                ..Default::default()
            },
            tether: TetherParams::default(),
            physics: PhysicsParams::default(),
            anchor_world_m: Vector3::new(-5.0, 0.0, 5.0),
            plane_point_world_m: Vector3::zeros(),
            tethered: false,
        };
        Plant::new(params, PlantState::at_rest(pos, att, [0.0; 4]))
    }

    #[test]
    fn every_foot_below_the_plane_is_in_contact_near_the_skip_height() {
        // The contact loop is skipped when the body origin is higher above the plane
        // than the farthest foot reaches: sweep heights across that bound at several
        // attitudes and count the feet below the plane directly.
        let mut seen_contacts = 0;
        for tilt in [0.0, 20.0, 45.0] {
            for (roll, pitch) in [(0.0, 0.0), (3.1, 0.2), (2.5, -0.6), (0.7, 1.3), (-1.2, 2.9)] {
                let att = UnitQuaternion::from_euler_angles(roll, pitch, 0.4);
                let probe = plant_at(Vector3::zeros(), att, tilt);
                let n = probe.frames().z_s();
                let reach = probe.feet_reach_m;
                for k in -40..=40 {
                    let h = reach + k as f64 * 0.005;
                    let plant = plant_at(n * h, att, tilt);
                    let below = plant
                        .feet_world_m()
                        .iter()
                        .filter(|f| n.dot(f) < 0.0)
                        .count();
                    let (f, _) = plant.evaluate(&plant.state);
                    assert_eq!(f.contacts as usize, below, "tilt {tilt} h {h}");
                    seen_contacts += below;
                }
            }
        }
        assert!(seen_contacts > 0, "the sweep reaches the plane");
    }
}
