//! State estimation for incline: 120 Hz motion capture fused with the IMU (issue 5).
//!
//! Data flow: sim (or the real mocap/IMU) → [`MocapPose`](incline_runtime::msg::MocapPose)
//! and [`ImuSample`](incline_runtime::msg::ImuSample) → [`Estimator`] →
//! [`StateEstimate`](incline_runtime::msg::StateEstimate) at IMU rate → controller. The
//! estimator process (`incline up`) and the in-process `incline sim` both wrap this
//! library; it reads no clock, does no IO and does not allocate after construction.
//!
//! - [`EstimatorMode::Eskf`]: a 15-state error-state Kalman filter (δp, δv, δθ, δb_g,
//!   δb_a; attitude error in the body frame) propagated with every IMU sample and
//!   corrected with every mocap pose at its capture time: a fixed history of
//!   [`HISTORY_CAPACITY`] IMU steps lets a delayed frame be applied in the past and the
//!   newer steps be re-propagated. Innovations are chi-square gated; non-finite inputs
//!   are dropped and counted ([`EstimatorCounters`]); without mocap the filter coasts
//!   on the IMU and flags the estimate `degraded` after a timeout.
//! - [`EstimatorMode::Differentiation`]: the paper's own estimator (Tognon et al.,
//!   IROS 2016, Sec. VI) for comparison — mocap position and attitude, velocity by
//!   filtered numerical differentiation, rate from the gyro.
//! - Tether outputs ([`tether`]): link angles φ, δ and rates (SPEC §1, §4 `J_q`), a
//!   taut flag with hysteresis, and the tension `f̂_L = −d·(m R (a_m − b_a) + f_R z_R)`
//!   from the translational dynamics of SPEC §2, low-pass filtered.

mod eskf;
mod estimator;
pub mod params;
pub mod tether;

pub use eskf::HISTORY_CAPACITY;
pub use estimator::{Estimator, EstimatorCounters};
pub use incline_runtime::ParamError;
pub use params::{EstimatorMode, EstimatorParams, ParamsError, TetherModel};
