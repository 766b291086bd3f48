//! What the recorder writes: each wire type of `incline_runtime::msg` and the
//! sim-side views (reference, flat state, tether, control, phase, timing) as JSON,
//! with a JSON Schema per type from the same field walk ([`Recordable::fields`]), so
//! schema and message cannot disagree; schema names are the types' versioned names.

use incline_controller::kinematics::link_state;
use incline_runtime::model::theta_a;
use incline_runtime::msg::{
    AutopilotText, ControllerStatus, GroundTruth, Header, ImuSample, LinkStatus, MocapPose,
    MotorCommand, StateEstimate, WireType,
};
use nalgebra::{Matrix3, Vector3};
use std::io::Write;

/// Writes one JSON object, or the JSON Schema of its type, from the same field walk.
///
/// In value mode each call appends `"name":value`; in schema mode it appends the
/// field's schema to `properties` and its name to `required`.
#[derive(Debug)]
pub struct Fields<'a> {
    out: &'a mut Vec<u8>,
    schema: bool,
    first: bool,
    required: Vec<&'static str>,
}

impl<'a> Fields<'a> {
    fn new(out: &'a mut Vec<u8>, schema: bool) -> Self {
        Fields {
            out,
            schema,
            first: true,
            required: Vec::new(),
        }
    }

    fn key(&mut self, name: &'static str) {
        if !self.first {
            self.out.push(b',');
        }
        self.first = false;
        self.out.push(b'"');
        self.out.extend_from_slice(name.as_bytes());
        self.out.extend_from_slice(b"\":");
        if self.schema {
            self.required.push(name);
        }
    }

    fn number(&mut self, v: f64) {
        // JSON has no NaN or infinity: write null (the schema then flags it).
        if !v.is_finite() {
            self.out.extend_from_slice(b"null");
        } else if v == 0.0 || (1e-5..1e15).contains(&v.abs()) {
            let _ = write!(self.out, "{v}");
        } else {
            let _ = write!(self.out, "{v:e}");
        }
    }

    /// A real number.
    pub fn num(&mut self, name: &'static str, v: f64) {
        self.key(name);
        if self.schema {
            self.out.extend_from_slice(br#"{"type":"number"}"#);
        } else {
            self.number(v);
        }
    }

    /// A real number that may be absent: in the schema a number that is not required,
    /// in a message left out when absent (or not finite). Not `["number","null"]`:
    /// Foxglove's and Lichtblick's JSON-schema readers refuse type unions and then drop
    /// the whole channel ("Unsupported type ["number","null"]", seen in Lichtblick 1.28).
    pub fn opt_num(&mut self, name: &'static str, v: Option<f64>) {
        if self.schema {
            self.key(name);
            self.required.pop();
            self.out.extend_from_slice(br#"{"type":"number"}"#);
        } else if let Some(v) = v.filter(|v| v.is_finite()) {
            self.key(name);
            self.number(v);
        }
    }

    /// A non-negative integer.
    pub fn int(&mut self, name: &'static str, v: u64) {
        self.key(name);
        if self.schema {
            self.out
                .extend_from_slice(br#"{"type":"integer","minimum":0}"#);
        } else {
            let _ = write!(self.out, "{v}");
        }
    }

    pub fn boolean(&mut self, name: &'static str, v: bool) {
        self.key(name);
        if self.schema {
            self.out.extend_from_slice(br#"{"type":"boolean"}"#);
        } else {
            self.out
                .extend_from_slice(if v { b"true" } else { b"false" });
        }
    }

    /// A string of plain identifier characters (phase names): not escaped.
    pub fn text(&mut self, name: &'static str, v: &str) {
        self.key(name);
        if self.schema {
            self.out.extend_from_slice(br#"{"type":"string"}"#);
        } else {
            self.out.push(b'"');
            for c in v
                .bytes()
                .filter(|c| *c != b'"' && *c != b'\\' && *c >= 0x20)
            {
                self.out.push(c);
            }
            self.out.push(b'"');
        }
    }

    /// Any text (the autopilot's STATUSTEXT): JSON-escaped.
    pub fn string(&mut self, name: &'static str, v: &str) {
        self.key(name);
        if self.schema {
            self.out.extend_from_slice(br#"{"type":"string"}"#);
        } else {
            self.out.push(b'"');
            for c in v.chars() {
                match c {
                    '"' => self.out.extend_from_slice(b"\\\""),
                    '\\' => self.out.extend_from_slice(b"\\\\"),
                    c if (c as u32) < 0x20 => {
                        let _ = write!(self.out, "\\u{:04x}", c as u32);
                    }
                    c => {
                        let mut b = [0u8; 4];
                        self.out.extend_from_slice(c.encode_utf8(&mut b).as_bytes());
                    }
                }
            }
            self.out.push(b'"');
        }
    }

    /// A fixed-length array of reals.
    pub fn nums(&mut self, name: &'static str, v: &[f64]) {
        self.key(name);
        if self.schema {
            let _ = write!(
                self.out,
                r#"{{"type":"array","items":{{"type":"number"}},"minItems":{n},"maxItems":{n}}}"#,
                n = v.len()
            );
        } else {
            self.out.push(b'[');
            for (i, x) in v.iter().enumerate() {
                if i > 0 {
                    self.out.push(b',');
                }
                self.number(*x);
            }
            self.out.push(b']');
        }
    }

    /// A nested object.
    pub fn object(&mut self, name: &'static str, f: impl FnOnce(&mut Fields)) {
        self.key(name);
        let schema = self.schema;
        write_object(self.out, schema, None, f);
    }

    /// The message header every message starts with.
    pub fn header(&mut self, h: &Header) {
        self.object("header", |f| {
            f.int("sample_time_ns", h.sample_time_ns);
            f.int("publish_time_ns", h.publish_time_ns);
            f.int("seq", h.seq);
        });
    }
}

fn write_object(out: &mut Vec<u8>, schema: bool, title: Option<&str>, f: impl FnOnce(&mut Fields)) {
    if schema {
        out.extend_from_slice(br#"{"type":"object","#);
        if let Some(t) = title {
            let _ = write!(out, r#""title":"{t}","#);
        }
        out.extend_from_slice(br#""properties":{"#);
    } else {
        out.push(b'{');
    }
    let mut fields = Fields::new(out, schema);
    f(&mut fields);
    let required = std::mem::take(&mut fields.required);
    if schema {
        out.extend_from_slice(br#"},"required":["#);
        for (i, r) in required.iter().enumerate() {
            if i > 0 {
                out.push(b',');
            }
            let _ = write!(out, r#""{r}""#);
        }
        out.extend_from_slice(b"]}");
    } else {
        out.push(b'}');
    }
}

/// A message type the recorder can write: its default topic, schema name, header
/// and fields.
pub trait Recordable: Default {
    /// Default topic name.
    const TOPIC: &'static str;
    /// Schema name: the wire type's pinned versioned name.
    const SCHEMA_NAME: &'static str;
    fn header(&self) -> &Header;
    fn fields(&self, f: &mut Fields);

    /// The JSON Schema of this type.
    fn json_schema() -> Vec<u8> {
        let mut out = Vec::new();
        let d = Self::default();
        write_object(&mut out, true, Some(Self::SCHEMA_NAME), |f| d.fields(f));
        out
    }
}

/// Writes `msg` as JSON into `out` (cleared first).
pub fn to_json<T: Recordable>(msg: &T, out: &mut Vec<u8>) {
    out.clear();
    write_object(out, false, None, |f| msg.fields(f));
}

fn quat(f: &mut Fields, name: &'static str, q: &[f64; 4]) {
    f.nums(name, q);
}

impl Recordable for MocapPose {
    const TOPIC: &'static str = "/mocap";
    const SCHEMA_NAME: &'static str = <Self as WireType>::TYPE_NAME;
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.nums("pos_world_m", &self.pos_world_m);
        quat(f, "quat_world_from_body_wxyz", &self.quat_world_from_body);
    }
}

impl Recordable for ImuSample {
    const TOPIC: &'static str = "/imu";
    const SCHEMA_NAME: &'static str = <Self as WireType>::TYPE_NAME;
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.nums("gyro_body_radps", &self.gyro_body_radps);
        f.nums("accel_body_mps2", &self.accel_body_mps2);
    }
}

impl Recordable for StateEstimate {
    const TOPIC: &'static str = "/estimate";
    const SCHEMA_NAME: &'static str = <Self as WireType>::TYPE_NAME;
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.nums("pos_world_m", &self.pos_world_m);
        f.nums("vel_world_mps", &self.vel_world_mps);
        quat(f, "quat_world_from_body_wxyz", &self.quat_world_from_body);
        f.nums("rate_body_radps", &self.rate_body_radps);
        f.nums("gyro_bias_radps", &self.gyro_bias_radps);
        f.nums("accel_bias_mps2", &self.accel_bias_mps2);
        f.nums("covariance_diag", &self.covariance_diag);
        f.nums("link_angles_rad", &self.link_angles_rad);
        f.nums("link_rates_radps", &self.link_rates_radps);
        f.num("tension_n", self.tension_n);
        f.boolean("taut", self.taut != 0);
        f.boolean("degraded", self.degraded != 0);
        f.opt_num("mocap_age_s", self.mocap_age_s());
    }
}

impl Recordable for MotorCommand {
    const TOPIC: &'static str = "/motor_command";
    const SCHEMA_NAME: &'static str = <Self as WireType>::TYPE_NAME;
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.nums("rotor_speed_radps", &self.rotor_speed_radps);
        f.boolean("armed", self.armed != 0);
        f.int("phase", self.phase as u64);
    }
}

impl Recordable for ControllerStatus {
    const TOPIC: &'static str = "/controller_status";
    const SCHEMA_NAME: &'static str = <Self as WireType>::TYPE_NAME;
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.nums("q_rad", &self.q_rad);
        f.nums("q_dot_radps", &self.q_dot_radps);
        f.nums("q_ddot_radps2", &self.q_ddot_radps2);
        f.num("theta_a_rad", self.theta_a_rad);
        f.num("yaw_rad", self.yaw_rad);
        f.num("thrust_n", self.thrust_n);
        f.num("nominal_tension_n", self.nominal_tension_n);
        f.int("phase", self.phase as u64);
        f.boolean("tethered", self.tethered != 0);
    }
}

impl Recordable for GroundTruth {
    const TOPIC: &'static str = "/truth";
    const SCHEMA_NAME: &'static str = <Self as WireType>::TYPE_NAME;
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.nums("pos_world_m", &self.pos_world_m);
        f.nums("vel_world_mps", &self.vel_world_mps);
        quat(f, "quat_world_from_body_wxyz", &self.quat_world_from_body);
        f.nums("rate_body_radps", &self.rate_body_radps);
        f.nums("rotor_speed_radps", &self.rotor_speed_radps);
        f.num("tension_n", self.tension_n);
        f.num("normal_force_n", self.normal_force_n);
        f.int("contacts", self.contacts as u64);
    }
}

impl Recordable for LinkStatus {
    const TOPIC: &'static str = "/link_status";
    const SCHEMA_NAME: &'static str = <Self as WireType>::TYPE_NAME;
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.int("last_heartbeat_ns", self.last_heartbeat_ns);
        f.int("custom_mode", self.custom_mode as u64);
        f.boolean("armed", self.armed != 0);
        f.boolean("offboard", self.offboard != 0);
        f.boolean("link_lost", self.link_lost != 0);
        f.int("timesync_rtt_ns", self.timesync_rtt_ns);
        f.int("frames_dropped", self.frames_dropped);
        f.int("frames_received", self.frames_received);
    }
}

impl Recordable for AutopilotText {
    const TOPIC: &'static str = "/autopilot/statustext";
    const SCHEMA_NAME: &'static str = <Self as WireType>::TYPE_NAME;
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.int("severity", self.severity as u64);
        f.text("severity_name", AutopilotText::severity_name(self.severity));
        f.string("text", &self.text());
    }
}

/// The controller's flat reference y_d and its derivatives (paper Sec. V-C).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReferenceSample {
    pub header: Header,
    /// φ_d, δ_d, rad.
    pub q_rad: [f64; 2],
    pub q_dot_radps: [f64; 2],
    pub q_ddot_radps2: [f64; 2],
    /// ϑ_A,d, rad.
    pub theta_a_rad: f64,
    pub yaw_rad: f64,
    /// Feed-forward body rate of the nominal attitude, rad/s.
    pub rate_body_radps: [f64; 3],
}

impl Recordable for ReferenceSample {
    const TOPIC: &'static str = "/reference";
    const SCHEMA_NAME: &'static str = "incline::FlatReference/v1";
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.num("phi_rad", self.q_rad[0]);
        f.num("delta_rad", self.q_rad[1]);
        f.num("phi_rate_radps", self.q_dot_radps[0]);
        f.num("delta_rate_radps", self.q_dot_radps[1]);
        f.num("phi_acc_radps2", self.q_ddot_radps2[0]);
        f.num("delta_acc_radps2", self.q_ddot_radps2[1]);
        f.num("theta_a_rad", self.theta_a_rad);
        f.num("yaw_rad", self.yaw_rad);
        f.nums("rate_body_radps", &self.rate_body_radps);
    }
}

/// The flat output y = [φ, δ, ϑ_A, ψ] and q̇ of a vehicle state (paper Sec. V).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FlatState {
    pub header: Header,
    pub phi_rad: f64,
    pub delta_rad: f64,
    pub phi_rate_radps: f64,
    pub delta_rate_radps: f64,
    pub theta_a_rad: f64,
    pub yaw_rad: f64,
    /// |p_R − p_A|, m (the cable length plus its stretch when taut).
    pub link_radius_m: f64,
}

impl FlatState {
    /// The flat output of a state tethered at `anchor_world_m`.
    pub fn of(
        header: Header,
        pos_world_m: &Vector3<f64>,
        vel_world_mps: &Vector3<f64>,
        world_from_body: &Matrix3<f64>,
        anchor_world_m: &Vector3<f64>,
        world_from_anchor: &Matrix3<f64>,
        length_m: f64,
    ) -> Self {
        let link = link_state(
            pos_world_m,
            vel_world_mps,
            anchor_world_m,
            world_from_anchor,
            length_m,
        );
        let z_r: Vector3<f64> = world_from_body.column(2).into();
        let x_r: Vector3<f64> = world_from_body.column(0).into();
        FlatState {
            header,
            phi_rad: link.q.x,
            delta_rad: link.q.y,
            phi_rate_radps: link.q_dot.x,
            delta_rate_radps: link.q_dot.y,
            theta_a_rad: theta_a(world_from_anchor, &z_r),
            yaw_rad: x_r.y.atan2(x_r.x),
            link_radius_m: link.radius_m,
        }
    }
}

impl Recordable for FlatState {
    const TOPIC: &'static str = "/truth/flat";
    const SCHEMA_NAME: &'static str = "incline::FlatState/v1";
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.num("phi_rad", self.phi_rad);
        f.num("delta_rad", self.delta_rad);
        f.num("phi_rate_radps", self.phi_rate_radps);
        f.num("delta_rate_radps", self.delta_rate_radps);
        f.num("theta_a_rad", self.theta_a_rad);
        f.num("yaw_rad", self.yaw_rad);
        f.num("link_radius_m", self.link_radius_m);
    }
}

/// Tether tension: the plant's, the reference's nominal f_L,n and the estimate f̂_L.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TetherSample {
    pub header: Header,
    pub true_n: f64,
    /// f_L,n(y_d) (eq. 18); None while the controller has no tethered reference.
    pub nominal_n: Option<f64>,
    /// f̂_L from the estimator; None when it does not run.
    pub estimated_n: Option<f64>,
}

impl Recordable for TetherSample {
    const TOPIC: &'static str = "/tether";
    const SCHEMA_NAME: &'static str = "incline::Tether/v1";
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.num("true_n", self.true_n);
        f.opt_num("nominal_n", self.nominal_n);
        f.opt_num("estimated_n", self.estimated_n);
    }
}

/// What the controller commands besides the rotor speeds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ControlSample {
    pub header: Header,
    pub armed: bool,
    /// Collective thrust f_R, N.
    pub thrust_n: f64,
    pub torque_body_nm: [f64; 3],
    /// Commanded rotor forces f_i = k_f w_i² (0 when disarmed), N, PX4 quad-× order.
    pub rotor_force_n: [f64; 4],
}

impl Recordable for ControlSample {
    const TOPIC: &'static str = "/control";
    const SCHEMA_NAME: &'static str = "incline::Control/v1";
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.boolean("armed", self.armed);
        f.num("thrust_n", self.thrust_n);
        f.nums("torque_body_nm", &self.torque_body_nm);
        f.nums("rotor_force_n", &self.rotor_force_n);
    }
}

/// A mission phase change (published on change only).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PhaseChange {
    pub header: Header,
    pub name: &'static str,
    pub index: u8,
}

impl Recordable for PhaseChange {
    const TOPIC: &'static str = "/phase";
    const SCHEMA_NAME: &'static str = "incline::Phase/v1";
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.text("name", self.name);
        f.int("index", self.index as u64);
    }
}

/// Wall time of one control period of the in-process loop (`incline sim`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTiming {
    pub header: Header,
    /// Wall time from the end of one observed step to the start of the next: the
    /// physics substeps, sensors, estimator and controller of one period; the
    /// recorder's own time is excluded. µs.
    pub step_wall_us: f64,
    /// The simulated control period, µs.
    pub period_us: f64,
}

impl Recordable for StepTiming {
    const TOPIC: &'static str = "/timing";
    const SCHEMA_NAME: &'static str = "incline::StepTiming/v1";
    fn header(&self) -> &Header {
        &self.header
    }
    fn fields(&self, f: &mut Fields) {
        f.header(&self.header);
        f.num("step_wall_us", self.step_wall_us);
        f.num("period_us", self.period_us);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json(v: &[u8]) -> serde_json::Value {
        serde_json::from_slice(v).expect("valid JSON")
    }

    #[test]
    fn schema_lists_every_field_the_message_writes() {
        let m = StateEstimate {
            tension_n: 4.5,
            taut: 1,
            ..Default::default()
        };
        let mut buf = Vec::new();
        to_json(&m, &mut buf);
        let value = json(&buf);
        let schema = json(&StateEstimate::json_schema());
        let props = schema["properties"].as_object().unwrap();
        let keys = value.as_object().unwrap();
        assert_eq!(
            props.keys().collect::<Vec<_>>(),
            keys.keys().collect::<Vec<_>>()
        );
        assert_eq!(schema["title"], "incline::StateEstimate/v2");
        assert_eq!(value["tension_n"], 4.5);
        assert_eq!(value["taut"], true);
        assert_eq!(value["covariance_diag"].as_array().unwrap().len(), 15);
        // Every field is required but the optional mocap age (here present: 0 s).
        let required = schema["required"].as_array().unwrap();
        assert_eq!(value["mocap_age_s"], 0.0);
        assert!(!required.iter().any(|r| r == "mocap_age_s"));
        assert_eq!(required.len(), keys.len() - 1);
    }

    #[test]
    fn autopilot_text_is_escaped_json_with_its_severity_name() {
        let t = AutopilotText::new(Header::default(), 2, "say \"hi\" \\ \u{1}ok é");
        let mut buf = Vec::new();
        to_json(&t, &mut buf);
        let v = json(&buf);
        assert_eq!(v["text"], "say \"hi\" \\ \u{1}ok é");
        assert_eq!(v["severity"], 2);
        assert_eq!(v["severity_name"], "critical");
        let schema = json(&AutopilotText::json_schema());
        assert_eq!(schema["title"], "incline::AutopilotText/v1");
        assert_eq!(schema["properties"]["text"]["type"], "string");
    }

    #[test]
    fn numbers_round_trip_and_absent_or_non_finite_options_are_left_out() {
        let t = TetherSample {
            true_n: 1.234_567_890_123e-9,
            nominal_n: Some(f64::NAN),
            estimated_n: None,
            ..Default::default()
        };
        let mut buf = Vec::new();
        to_json(&t, &mut buf);
        let v = json(&buf);
        assert_eq!(v["true_n"].as_f64(), Some(1.234_567_890_123e-9));
        let obj = v.as_object().unwrap();
        assert!(!obj.contains_key("nominal_n") && !obj.contains_key("estimated_n"));
        // The schema: plain numbers (no type unions), not required.
        let schema = json(&TetherSample::json_schema());
        assert_eq!(schema["properties"]["nominal_n"]["type"], "number");
        let required: Vec<&str> = schema["required"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_str().unwrap())
            .collect();
        assert!(required.contains(&"true_n") && !required.contains(&"nominal_n"));
    }
}
