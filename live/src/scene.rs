//! The 3D scene of a run in Foxglove's well-known schemas (protobuf, the SDK's own
//! encoding), live and in MCAP.
//!
//! - [`SceneGeometry`]: what does not move (anchor, slope, landing point, vehicle
//!   shape), from the landing analysis and the parameters.
//! - Pure builders: [`frame_transform`], [`pose_in_frame`], [`tether_update`],
//!   [`slope_update`], [`landing_update`], [`vehicle_update`], [`reference_update`],
//!   [`phase_log`].
//! - [`SceneBuilder`]: turns a stream of vehicle poses, controller statuses and phase
//!   changes into [`SceneMessage`]s at the scene rate (static entities at 1 Hz, so a
//!   client that connects late still sees them).
//! - [`McapScene`]: the scene channels of an `mcap::Writer` (the recorder's).
//!
//! Frames: `world` (z up, as the model's world frame) and `body` (the vehicle's body
//! frame, z down), linked by the `/tf` transform.

use foxglove::messages::{
    line_primitive, log, Color, CubePrimitive, CylinderPrimitive, Duration, FrameTransform,
    LinePrimitive, Log, Point3, Pose, PoseInFrame, Quaternion, SceneEntity, SceneUpdate,
    SpherePrimitive, TextPrimitive, Timestamp, Vector3 as FgVector3,
};
use foxglove::{Encode, Schema};
use incline_controller::analysis::LandingAnalysis;
use incline_controller::Phase;
use incline_runtime::model::{link_dir_anchor, TetherParams, VehicleParams};
use incline_runtime::msg::{ControllerStatus, GroundTruth, MocapPose, StateEstimate};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use std::collections::{BTreeMap, VecDeque};
use std::io::{Seek, Write};

/// The fixed frame of the scene.
pub const WORLD_FRAME: &str = "world";
/// The vehicle's body frame (child of [`WORLD_FRAME`] in `/tf`).
pub const BODY_FRAME: &str = "body";

/// What does not move during a run.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneGeometry {
    /// p_A, world, m.
    pub anchor_world_m: Vector3<f64>,
    /// [x_S y_S z_S] and [x_A y_A z_A] in world.
    pub world_from_slope: Matrix3<f64>,
    pub world_from_anchor: Matrix3<f64>,
    /// p*_L and the CoM at touchdown, world, m.
    pub landing_point_world_m: Vector3<f64>,
    pub touchdown_pos_world_m: Vector3<f64>,
    /// Cable length l, m.
    pub tether_length_m: f64,
    /// Where the tether attaches, body frame, m.
    pub tether_attach_body_m: Vector3<f64>,
    /// Tension at inclined hover, N: the tether line is green there.
    pub hover_tension_n: f64,
    /// Rotor centres and lander feet, body frame, m.
    pub rotor_positions_body_m: [Vector3<f64>; 4],
    pub lander_positions_body_m: [Vector3<f64>; 4],
    /// Drawn rotor disc radius, m.
    pub rotor_radius_m: f64,
}

impl SceneGeometry {
    /// The geometry of a run from its landing analysis and parameters.
    pub fn new(a: &LandingAnalysis, vehicle: &VehicleParams, tether: &TetherParams) -> Self {
        SceneGeometry {
            anchor_world_m: a.anchor_world_m,
            world_from_slope: a.frames.world_from_slope,
            world_from_anchor: a.frames.world_from_anchor,
            landing_point_world_m: a.landing_point_world_m,
            touchdown_pos_world_m: a.touchdown_pos_world_m,
            tether_length_m: tether.length_m,
            tether_attach_body_m: Vector3::from(vehicle.tether_attach_body_m),
            hover_tension_n: a.tension_n,
            rotor_positions_body_m: vehicle.rotor_positions_body_m(),
            lander_positions_body_m: vehicle.lander_positions_body_m(),
            rotor_radius_m: (vehicle.arm_length_m * 0.45).max(0.02),
        }
    }

    /// The tension that colours the tether green: the hover tension, or 1 N on a
    /// horizontal surface (no tension at hover).
    pub fn tension_scale_n(&self) -> f64 {
        if self.hover_tension_n.is_finite() && self.hover_tension_n > 0.1 {
            self.hover_tension_n
        } else {
            1.0
        }
    }
}

/// The vehicle's pose from whichever source a process has (truth in sim, the estimate
/// or the mocap on a vehicle).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VehiclePose {
    /// Time of the sample, ns (the scene messages' timestamp).
    pub sample_time_ns: u64,
    pub pos_world_m: [f64; 3],
    /// world_from_body, [w, x, y, z].
    pub quat_world_from_body: [f64; 4],
    /// Tether tension, N, when the source knows it.
    pub tension_n: Option<f64>,
}

impl From<&GroundTruth> for VehiclePose {
    fn from(m: &GroundTruth) -> Self {
        VehiclePose {
            sample_time_ns: m.header.sample_time_ns,
            pos_world_m: m.pos_world_m,
            quat_world_from_body: m.quat_world_from_body,
            tension_n: Some(m.tension_n),
        }
    }
}

impl From<&StateEstimate> for VehiclePose {
    fn from(m: &StateEstimate) -> Self {
        VehiclePose {
            sample_time_ns: m.header.sample_time_ns,
            pos_world_m: m.pos_world_m,
            quat_world_from_body: m.quat_world_from_body,
            tension_n: Some(m.tension_n),
        }
    }
}

impl From<&MocapPose> for VehiclePose {
    fn from(m: &MocapPose) -> Self {
        VehiclePose {
            sample_time_ns: m.header.sample_time_ns,
            pos_world_m: m.pos_world_m,
            quat_world_from_body: m.quat_world_from_body,
            tension_n: None,
        }
    }
}

/// A timestamp from ns of the run's clock (simulated or CLOCK_MONOTONIC).
pub fn timestamp(t_ns: u64) -> Timestamp {
    let sec = (t_ns / 1_000_000_000).min(u32::MAX as u64) as u32;
    Timestamp::new(sec, (t_ns % 1_000_000_000) as u32)
}

fn v3(v: &Vector3<f64>) -> FgVector3 {
    FgVector3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn p3(v: &Vector3<f64>) -> Point3 {
    Point3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn quat_of(r: &Matrix3<f64>) -> Quaternion {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

/// A unit quaternion from [w, x, y, z]; identity when it is not finite or zero.
fn quat_wxyz(q: &[f64; 4]) -> Quaternion {
    let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    if !n.is_finite() || n < 1e-9 {
        return Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        };
    }
    Quaternion {
        x: q[1] / n,
        y: q[2] / n,
        z: q[3] / n,
        w: q[0] / n,
    }
}

fn identity_pose() -> Pose {
    Pose {
        position: Some(FgVector3::default()),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

fn pose_at(p: &Vector3<f64>, r: &Matrix3<f64>) -> Pose {
    Pose {
        position: Some(v3(p)),
        orientation: Some(quat_of(r)),
    }
}

const fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn entity(t_ns: u64, frame: &str, id: &str) -> SceneEntity {
    SceneEntity {
        timestamp: Some(timestamp(t_ns)),
        frame_id: frame.to_string(),
        id: id.to_string(),
        lifetime: Some(Duration::default()),
        ..Default::default()
    }
}

/// `/tf`: the body frame in the world frame.
pub fn frame_transform(v: &VehiclePose) -> FrameTransform {
    FrameTransform {
        timestamp: Some(timestamp(v.sample_time_ns)),
        parent_frame_id: WORLD_FRAME.to_string(),
        child_frame_id: BODY_FRAME.to_string(),
        translation: Some(FgVector3 {
            x: v.pos_world_m[0],
            y: v.pos_world_m[1],
            z: v.pos_world_m[2],
        }),
        rotation: Some(quat_wxyz(&v.quat_world_from_body)),
    }
}

/// `/scene/vehicle_pose`: the vehicle's pose in the world frame.
pub fn pose_in_frame(v: &VehiclePose) -> PoseInFrame {
    let t = frame_transform(v);
    PoseInFrame {
        timestamp: t.timestamp,
        frame_id: WORLD_FRAME.to_string(),
        pose: Some(Pose {
            position: t.translation,
            orientation: t.rotation,
        }),
    }
}

/// The tether's colour at `tension_n`: grey-blue when slack, green at the hover
/// tension `scale_n`, red at twice it and above; grey when unknown.
pub fn tension_color(tension_n: Option<f64>, scale_n: f64) -> Color {
    let Some(f) = tension_n.filter(|f| f.is_finite()) else {
        return rgba(0.6, 0.6, 0.6, 1.0);
    };
    let s = (f / scale_n).clamp(0.0, 2.0);
    if f <= 1e-3 {
        rgba(0.45, 0.55, 0.8, 1.0)
    } else if s <= 1.0 {
        // Slack blue to green.
        rgba(0.45 * (1.0 - s), 0.55 + 0.3 * s, 0.8 * (1.0 - s), 1.0)
    } else {
        // Green to red.
        let u = s - 1.0;
        rgba(0.9 * u, 0.85 * (1.0 - u), 0.0, 1.0)
    }
}

/// Where the tether attaches, world frame, m.
pub fn attachment_world_m(g: &SceneGeometry, v: &VehiclePose) -> Vector3<f64> {
    let [w, x, y, z] = v.quat_world_from_body;
    let q = nalgebra::Quaternion::new(w, x, y, z);
    let r = if q.norm() > 1e-9 && q.coords.iter().all(|c| c.is_finite()) {
        UnitQuaternion::from_quaternion(q)
    } else {
        UnitQuaternion::identity()
    };
    Vector3::from(v.pos_world_m) + r * g.tether_attach_body_m
}

/// `/scene/tether`: the cable from the anchor to the attachment, coloured by tension,
/// with the tension as a label at its middle.
pub fn tether_update(g: &SceneGeometry, v: &VehiclePose) -> SceneUpdate {
    let attach = attachment_world_m(g, v);
    let color = tension_color(v.tension_n, g.tension_scale_n());
    let mut e = entity(v.sample_time_ns, WORLD_FRAME, "tether");
    e.lines.push(LinePrimitive {
        r#type: line_primitive::Type::LineStrip as i32,
        pose: Some(identity_pose()),
        thickness: 0.015,
        scale_invariant: false,
        points: vec![p3(&g.anchor_world_m), p3(&attach)],
        color: Some(color),
        ..Default::default()
    });
    let mid = (g.anchor_world_m + attach) * 0.5;
    e.texts.push(TextPrimitive {
        pose: Some(pose_at(&mid, &Matrix3::identity())),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: Some(color),
        text: match v.tension_n.filter(|f| f.is_finite()) {
            Some(f) => format!("{f:.2} N"),
            None => "tension ?".to_string(),
        },
    });
    e.metadata.push(foxglove::messages::KeyValuePair {
        key: "tension_n".to_string(),
        value: v.tension_n.map_or("null".to_string(), |f| f.to_string()),
    });
    SceneUpdate {
        entities: vec![e],
        ..Default::default()
    }
}

/// Side of the drawn slope patch, m: a bit more than the tether's reach.
pub fn slope_patch_side_m(g: &SceneGeometry) -> f64 {
    (2.5 * g.tether_length_m).max(1.0)
}

/// `/scene/slope`: the slope as a thin plane patch through the landing point (normal
/// z_S), and the anchor as a sphere.
pub fn slope_update(g: &SceneGeometry, t_ns: u64) -> SceneUpdate {
    const THICKNESS_M: f64 = 0.01;
    let side = slope_patch_side_m(g);
    let z_s: Vector3<f64> = g.world_from_slope.column(2).into();
    // The patch's top face is the slope plane; its centre sits uphill of the landing
    // point towards the anchor so that both lie on it.
    let x_s: Vector3<f64> = g.world_from_slope.column(0).into();
    let centre = g.landing_point_world_m - z_s * (THICKNESS_M / 2.0) - x_s * (0.25 * side);
    let mut plane = entity(t_ns, WORLD_FRAME, "slope");
    plane.cubes.push(CubePrimitive {
        pose: Some(pose_at(&centre, &g.world_from_slope)),
        size: Some(FgVector3 {
            x: side,
            y: side,
            z: THICKNESS_M,
        }),
        color: Some(rgba(0.62, 0.5, 0.36, 0.75)),
    });
    // The downhill direction x_S as a line on the plane.
    plane.lines.push(LinePrimitive {
        r#type: line_primitive::Type::LineStrip as i32,
        pose: Some(identity_pose()),
        thickness: 3.0,
        scale_invariant: true,
        points: vec![
            p3(&g.landing_point_world_m),
            p3(&(g.landing_point_world_m + x_s * (0.25 * side))),
        ],
        color: Some(rgba(0.35, 0.25, 0.15, 1.0)),
        ..Default::default()
    });
    let mut anchor = entity(t_ns, WORLD_FRAME, "anchor");
    anchor.spheres.push(SpherePrimitive {
        pose: Some(pose_at(&g.anchor_world_m, &Matrix3::identity())),
        size: Some(FgVector3 {
            x: 0.05,
            y: 0.05,
            z: 0.05,
        }),
        color: Some(rgba(0.1, 0.1, 0.1, 1.0)),
    });
    anchor
        .texts
        .push(label(&(g.anchor_world_m + z_s * 0.08), "anchor"));
    SceneUpdate {
        entities: vec![plane, anchor],
        ..Default::default()
    }
}

fn label(p: &Vector3<f64>, text: &str) -> TextPrimitive {
    TextPrimitive {
        pose: Some(pose_at(p, &Matrix3::identity())),
        billboard: true,
        font_size: 12.0,
        scale_invariant: true,
        color: Some(rgba(1.0, 1.0, 1.0, 1.0)),
        text: text.to_string(),
    }
}

/// `/scene/landing`: the landing point p*_L as a disc on the slope and the CoM at
/// touchdown as a small sphere.
pub fn landing_update(g: &SceneGeometry, t_ns: u64) -> SceneUpdate {
    let z_s: Vector3<f64> = g.world_from_slope.column(2).into();
    let mut e = entity(t_ns, WORLD_FRAME, "landing_point");
    e.cylinders.push(CylinderPrimitive {
        pose: Some(pose_at(
            &(g.landing_point_world_m + z_s * 0.002),
            &g.world_from_slope,
        )),
        size: Some(FgVector3 {
            x: 0.3,
            y: 0.3,
            z: 0.004,
        }),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: Some(rgba(0.95, 0.8, 0.1, 0.9)),
    });
    e.spheres.push(SpherePrimitive {
        pose: Some(pose_at(&g.touchdown_pos_world_m, &Matrix3::identity())),
        size: Some(FgVector3 {
            x: 0.04,
            y: 0.04,
            z: 0.04,
        }),
        color: Some(rgba(0.95, 0.8, 0.1, 0.6)),
    });
    e.texts.push(label(
        &(g.landing_point_world_m + z_s * 0.1),
        "landing point",
    ));
    SceneUpdate {
        entities: vec![e],
        ..Default::default()
    }
}

/// `/scene/vehicle`: the quadrotor's arms, rotor discs and legs in the body frame
/// (frame-locked, so it follows `/tf`).
pub fn vehicle_update(g: &SceneGeometry, t_ns: u64) -> SceneUpdate {
    let mut e = entity(t_ns, BODY_FRAME, "vehicle");
    e.frame_locked = true;
    let origin = Vector3::zeros();
    let mut arms = Vec::new();
    for r in &g.rotor_positions_body_m {
        arms.push(p3(&origin));
        arms.push(p3(r));
    }
    for l in &g.lander_positions_body_m {
        // Leg from the arm plane down to the foot.
        arms.push(p3(&Vector3::new(l.x * 0.6, l.y * 0.6, 0.0)));
        arms.push(p3(l));
    }
    e.lines.push(LinePrimitive {
        r#type: line_primitive::Type::LineList as i32,
        pose: Some(identity_pose()),
        thickness: 0.012,
        scale_invariant: false,
        points: arms,
        color: Some(rgba(0.15, 0.15, 0.15, 1.0)),
        ..Default::default()
    });
    for r in &g.rotor_positions_body_m {
        // Front rotors (body x > 0) red, rear ones grey.
        let color = if r.x > 0.0 {
            rgba(0.85, 0.2, 0.2, 0.6)
        } else {
            rgba(0.5, 0.5, 0.5, 0.6)
        };
        e.cylinders.push(CylinderPrimitive {
            pose: Some(pose_at(r, &Matrix3::identity())),
            size: Some(FgVector3 {
                x: 2.0 * g.rotor_radius_m,
                y: 2.0 * g.rotor_radius_m,
                z: 0.01,
            }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: Some(color),
        });
    }
    e.cubes.push(CubePrimitive {
        pose: Some(identity_pose()),
        size: Some(FgVector3 {
            x: 0.12,
            y: 0.08,
            z: 0.05,
        }),
        color: Some(rgba(0.2, 0.3, 0.6, 1.0)),
    });
    SceneUpdate {
        entities: vec![e],
        ..Default::default()
    }
}

/// Where the reference puts the CoM: p_A + l R_A d_A(φ_d, δ_d), world, m.
pub fn reference_point_world_m(g: &SceneGeometry, s: &ControllerStatus) -> Vector3<f64> {
    g.anchor_world_m
        + g.world_from_anchor * link_dir_anchor(s.q_rad[0], s.q_rad[1]) * g.tether_length_m
}

/// `/scene/reference`: the recent reference trajectory as a line strip and its
/// current point as a sphere (empty entity list while there is no tethered reference).
pub fn reference_update(
    t_ns: u64,
    trail: &[Vector3<f64>],
    current: Option<&Vector3<f64>>,
) -> SceneUpdate {
    let mut e = entity(t_ns, WORLD_FRAME, "reference");
    if trail.len() >= 2 {
        e.lines.push(LinePrimitive {
            r#type: line_primitive::Type::LineStrip as i32,
            pose: Some(identity_pose()),
            thickness: 2.0,
            scale_invariant: true,
            points: trail.iter().map(p3).collect(),
            color: Some(rgba(0.2, 0.8, 1.0, 0.9)),
            ..Default::default()
        });
    }
    if let Some(p) = current {
        e.spheres.push(SpherePrimitive {
            pose: Some(pose_at(p, &Matrix3::identity())),
            size: Some(FgVector3 {
                x: 0.05,
                y: 0.05,
                z: 0.05,
            }),
            color: Some(rgba(0.2, 0.8, 1.0, 0.8)),
        });
    }
    SceneUpdate {
        entities: vec![e],
        ..Default::default()
    }
}

/// `/phase/log`: a phase change as a log line (abort as a warning).
pub fn phase_log(t_ns: u64, phase_index: u8) -> Log {
    let (name, level) = match Phase::from_index(phase_index) {
        Some(p) => {
            let abort = p == Phase::Abort;
            (
                p.name(),
                if abort {
                    log::Level::Warning
                } else {
                    log::Level::Info
                },
            )
        }
        None => ("unknown", log::Level::Warning),
    };
    Log {
        timestamp: Some(timestamp(t_ns)),
        level: level as i32,
        message: format!("phase {name} ({phase_index})"),
        name: "controller".to_string(),
        file: String::new(),
        line: 0,
    }
}

/// The scene's channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum SceneTopic {
    Tf,
    VehiclePose,
    Tether,
    Slope,
    Landing,
    Vehicle,
    Reference,
    PhaseLog,
}

impl SceneTopic {
    pub const ALL: [SceneTopic; 8] = [
        SceneTopic::Tf,
        SceneTopic::VehiclePose,
        SceneTopic::Tether,
        SceneTopic::Slope,
        SceneTopic::Landing,
        SceneTopic::Vehicle,
        SceneTopic::Reference,
        SceneTopic::PhaseLog,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SceneTopic::Tf => "/tf",
            SceneTopic::VehiclePose => "/scene/vehicle_pose",
            SceneTopic::Tether => "/scene/tether",
            SceneTopic::Slope => "/scene/slope",
            SceneTopic::Landing => "/scene/landing",
            SceneTopic::Vehicle => "/scene/vehicle",
            SceneTopic::Reference => "/scene/reference",
            SceneTopic::PhaseLog => "/phase/log",
        }
    }

    /// The Foxglove schema (name `foxglove.X`, encoding `protobuf`, a
    /// FileDescriptorSet) of the topic's messages.
    pub fn schema(self) -> Schema {
        let s = match self {
            SceneTopic::Tf => FrameTransform::get_schema(),
            SceneTopic::VehiclePose => PoseInFrame::get_schema(),
            SceneTopic::PhaseLog => Log::get_schema(),
            _ => SceneUpdate::get_schema(),
        };
        s.expect("well-known types have a schema")
    }
}

/// One scene message for one topic.
#[derive(Debug, Clone, PartialEq)]
pub enum SceneMessage {
    Transform(FrameTransform),
    Pose(PoseInFrame),
    Update(SceneTopic, SceneUpdate),
    Log(Log),
}

impl SceneMessage {
    pub fn topic(&self) -> SceneTopic {
        match self {
            SceneMessage::Transform(_) => SceneTopic::Tf,
            SceneMessage::Pose(_) => SceneTopic::VehiclePose,
            SceneMessage::Update(t, _) => *t,
            SceneMessage::Log(_) => SceneTopic::PhaseLog,
        }
    }

    /// Appends the protobuf encoding to `buf`.
    pub fn encode(&self, buf: &mut Vec<u8>) {
        // Encoding into a Vec cannot run out of space.
        let r = match self {
            SceneMessage::Transform(m) => m.encode(buf),
            SceneMessage::Pose(m) => m.encode(buf),
            SceneMessage::Update(_, m) => m.encode(buf),
            SceneMessage::Log(m) => m.encode(buf),
        };
        debug_assert!(r.is_ok());
    }
}

/// Rates of the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneConfig {
    /// Period of the moving entities (pose, tether, reference), ns of the run's clock.
    pub period_ns: u64,
    /// Period of the static entities (slope, landing point, vehicle shape), ns.
    pub static_period_ns: u64,
    /// Reference points kept in the trail (one per period).
    pub trail_len: usize,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            period_ns: 20_000_000,
            static_period_ns: 1_000_000_000,
            trail_len: 500,
        }
    }
}

fn due(last: &mut Option<u64>, t_ns: u64, period_ns: u64) -> bool {
    match *last {
        Some(l) if t_ns >= l && t_ns - l < period_ns => false,
        _ => {
            *last = Some(t_ns);
            true
        }
    }
}

/// Turns a run's vehicle poses, controller statuses and phases into scene messages
/// at the scene rate. Pure: time comes with the inputs.
#[derive(Debug, Clone)]
pub struct SceneBuilder {
    geometry: SceneGeometry,
    cfg: SceneConfig,
    last_vehicle_ns: Option<u64>,
    last_static_ns: Option<u64>,
    last_reference_ns: Option<u64>,
    last_phase: Option<u8>,
    trail: VecDeque<Vector3<f64>>,
}

impl SceneBuilder {
    pub fn new(geometry: SceneGeometry, cfg: SceneConfig) -> Self {
        SceneBuilder {
            geometry,
            cfg,
            last_vehicle_ns: None,
            last_static_ns: None,
            last_reference_ns: None,
            last_phase: None,
            trail: VecDeque::with_capacity(cfg.trail_len),
        }
    }

    pub fn geometry(&self) -> &SceneGeometry {
        &self.geometry
    }

    /// The static entities (slope, landing point, vehicle shape) at `t_ns`.
    pub fn static_messages(&self, t_ns: u64, out: &mut Vec<SceneMessage>) {
        let g = &self.geometry;
        out.push(SceneMessage::Update(
            SceneTopic::Slope,
            slope_update(g, t_ns),
        ));
        out.push(SceneMessage::Update(
            SceneTopic::Landing,
            landing_update(g, t_ns),
        ));
        out.push(SceneMessage::Update(
            SceneTopic::Vehicle,
            vehicle_update(g, t_ns),
        ));
    }

    /// A vehicle pose: `/tf`, the pose and the tether at the scene rate, the static
    /// entities at their rate. Non-finite poses are skipped.
    pub fn vehicle(&mut self, v: &VehiclePose, out: &mut Vec<SceneMessage>) {
        let t = v.sample_time_ns;
        if !v.pos_world_m.iter().all(|c| c.is_finite()) {
            return;
        }
        if due(&mut self.last_static_ns, t, self.cfg.static_period_ns) {
            self.static_messages(t, out);
        }
        if due(&mut self.last_vehicle_ns, t, self.cfg.period_ns) {
            out.push(SceneMessage::Transform(frame_transform(v)));
            out.push(SceneMessage::Pose(pose_in_frame(v)));
            out.push(SceneMessage::Update(
                SceneTopic::Tether,
                tether_update(&self.geometry, v),
            ));
        }
    }

    /// A controller status: the phase log on change, the reference at the scene rate
    /// (its trail restarts when the reference stops being the tethered one).
    pub fn status(&mut self, s: &ControllerStatus, out: &mut Vec<SceneMessage>) {
        let t = s.header.sample_time_ns;
        self.phase(t, s.phase, out);
        if s.tethered == 0 || !s.q_rad.iter().all(|q| q.is_finite()) {
            if !self.trail.is_empty() {
                self.trail.clear();
                out.push(SceneMessage::Update(
                    SceneTopic::Reference,
                    reference_update(t, &[], None),
                ));
            }
            return;
        }
        if due(&mut self.last_reference_ns, t, self.cfg.period_ns) {
            let p = reference_point_world_m(&self.geometry, s);
            if self.trail.len() >= self.cfg.trail_len.max(1) {
                self.trail.pop_front();
            }
            self.trail.push_back(p);
            let trail: Vec<_> = self.trail.iter().copied().collect();
            out.push(SceneMessage::Update(
                SceneTopic::Reference,
                reference_update(t, &trail, Some(&p)),
            ));
        }
    }

    /// A phase (index as `MotorCommand::phase`): a log line when it changes.
    pub fn phase(&mut self, t_ns: u64, phase_index: u8, out: &mut Vec<SceneMessage>) {
        if self.last_phase != Some(phase_index) {
            self.last_phase = Some(phase_index);
            out.push(SceneMessage::Log(phase_log(t_ns, phase_index)));
        }
    }
}

/// The scene channels of an MCAP file, encoded as the SDK encodes them (protobuf,
/// schema encoding `protobuf` with the SDK's FileDescriptorSet).
#[derive(Debug)]
pub struct McapScene {
    /// (channel id, next sequence) per topic, in [`SceneTopic::ALL`] order.
    channels: Vec<(SceneTopic, u16, u32)>,
    buf: Vec<u8>,
}

impl McapScene {
    /// Adds the schemas and channels of every scene topic to `w`.
    pub fn register<W: Write + Seek>(w: &mut mcap::Writer<W>) -> Result<Self, mcap::McapError> {
        let mut schemas: BTreeMap<String, u16> = BTreeMap::new();
        let mut channels = Vec::new();
        for topic in SceneTopic::ALL {
            let s = topic.schema();
            let id = match schemas.get(&s.name) {
                Some(id) => *id,
                None => {
                    let id = w.add_schema(&s.name, &s.encoding, &s.data)?;
                    schemas.insert(s.name.clone(), id);
                    id
                }
            };
            let ch = w.add_channel(id, topic.name(), "protobuf", &BTreeMap::new())?;
            channels.push((topic, ch, 0));
        }
        Ok(McapScene {
            channels,
            buf: Vec::with_capacity(4096),
        })
    }

    /// Writes `msgs`, received at `log_time_ns`; the publish time is the message's
    /// own timestamp.
    pub fn write<W: Write + Seek>(
        &mut self,
        w: &mut mcap::Writer<W>,
        log_time_ns: u64,
        msgs: &[SceneMessage],
    ) -> Result<(), mcap::McapError> {
        for m in msgs {
            let topic = m.topic();
            let Some(c) = self.channels.iter_mut().find(|c| c.0 == topic) else {
                continue;
            };
            c.2 += 1;
            self.buf.clear();
            m.encode(&mut self.buf);
            let header = mcap::records::MessageHeader {
                channel_id: c.1,
                sequence: c.2,
                log_time: log_time_ns,
                publish_time: message_time_ns(m).unwrap_or(log_time_ns),
            };
            w.write_to_known_channel(&header, &self.buf)?;
        }
        Ok(())
    }
}

/// The timestamp a scene message carries, ns.
pub fn message_time_ns(m: &SceneMessage) -> Option<u64> {
    let ts = match m {
        SceneMessage::Transform(x) => x.timestamp,
        SceneMessage::Pose(x) => x.timestamp,
        SceneMessage::Update(_, u) => u.entities.first().and_then(|e| e.timestamp),
        SceneMessage::Log(x) => x.timestamp,
    }?;
    Some(ts.total_nanos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use incline_controller::analysis::analyze;
    use incline_runtime::model::SlopeParams;

    fn geometry() -> SceneGeometry {
        let v = VehicleParams::default();
        let t = TetherParams::default();
        let a = analyze(&v, &SlopeParams::default(), &t, Vector3::zeros()).unwrap();
        SceneGeometry::new(&a, &v, &t)
    }

    fn pose(t_ns: u64) -> VehiclePose {
        VehiclePose {
            sample_time_ns: t_ns,
            pos_world_m: [1.0, 2.0, 3.0],
            quat_world_from_body: [1.0, 0.0, 0.0, 0.0],
            tension_n: Some(2.0),
        }
    }

    #[test]
    fn tension_colour_goes_from_slack_blue_through_green_to_red() {
        let scale = 4.0;
        let slack = tension_color(Some(0.0), scale);
        let hover = tension_color(Some(4.0), scale);
        let over = tension_color(Some(8.0), scale);
        let unknown = tension_color(None, scale);
        assert!(slack.b > slack.g * 0.9 && slack.r < 0.5);
        assert!(hover.g > 0.8 && hover.r < 1e-9 && hover.b < 1e-9);
        assert!(over.r > 0.8 && over.g < 1e-9);
        assert_eq!(unknown.r, unknown.g);
        assert_eq!(tension_color(Some(f64::NAN), scale), unknown);
        // Redder as the tension grows past the hover tension.
        let mut last = -1.0;
        for k in 0..=10 {
            let c = tension_color(Some(4.0 + 0.4 * k as f64), scale);
            assert!(c.r >= last);
            last = c.r;
        }
    }

    #[test]
    fn transform_normalises_the_quaternion_and_survives_a_zero_one() {
        let mut v = pose(5);
        v.quat_world_from_body = [2.0, 0.0, 0.0, 0.0];
        let t = frame_transform(&v);
        assert_eq!(t.rotation.unwrap().w, 1.0);
        assert_eq!(t.translation.unwrap().z, 3.0);
        v.quat_world_from_body = [0.0; 4];
        assert_eq!(frame_transform(&v).rotation.unwrap().w, 1.0);
        assert_eq!(t.timestamp.unwrap().total_nanos(), 5);
    }

    #[test]
    fn tether_runs_from_the_anchor_to_the_attachment() {
        let mut g = geometry();
        g.tether_attach_body_m = Vector3::new(0.0, 0.0, 0.1);
        let mut v = pose(1);
        // 90° about x: body z maps to world -y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        v.quat_world_from_body = [h, h, 0.0, 0.0];
        let u = tether_update(&g, &v);
        let pts = &u.entities[0].lines[0].points;
        assert_eq!(pts[0].x, g.anchor_world_m.x);
        assert!((pts[1].y - (2.0 - 0.1)).abs() < 1e-12);
        assert!((pts[1].z - 3.0).abs() < 1e-12);
        assert_eq!(u.entities[0].texts[0].text, "2.00 N");
    }

    #[test]
    fn builder_keeps_the_scene_rate_and_logs_phases_on_change_only() {
        let mut b = SceneBuilder::new(geometry(), SceneConfig::default());
        let mut out = Vec::new();
        for k in 0..500u64 {
            b.vehicle(&pose(k * 2_000_000), &mut out);
        }
        let count =
            |out: &[SceneMessage], t: SceneTopic| out.iter().filter(|m| m.topic() == t).count();
        assert_eq!(count(&out, SceneTopic::Tf), 50);
        assert_eq!(count(&out, SceneTopic::Tether), 50);
        assert_eq!(count(&out, SceneTopic::Slope), 1);
        out.clear();
        for (k, p) in [6u8, 6, 7, 7, 7, 8].iter().enumerate() {
            b.phase(k as u64, *p, &mut out);
        }
        let logs: Vec<_> = out
            .iter()
            .filter_map(|m| match m {
                SceneMessage::Log(l) => Some(l.clone()),
                _ => None,
            })
            .collect();
        assert_eq!(logs.len(), 3);
        assert_eq!(logs[2].message, "phase abort (8)");
        assert_eq!(logs[2].level, log::Level::Warning as i32);
        // A non-finite pose draws nothing.
        out.clear();
        let mut bad = pose(10_000_000_000);
        bad.pos_world_m[0] = f64::NAN;
        b.vehicle(&bad, &mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn every_topic_has_a_foxglove_protobuf_schema() {
        for t in SceneTopic::ALL {
            let s = t.schema();
            assert!(s.name.starts_with("foxglove."), "{}", s.name);
            assert_eq!(s.encoding, "protobuf");
            assert!(!s.data.is_empty());
        }
    }
}
