//! State estimation for incline: 120 Hz motion capture fused with the IMU (issue 5).
//!
//! Data flow: sim (or the real mocap/IMU) → [`MocapPose`](incline_runtime::msg::MocapPose)
//! and [`ImuSample`](incline_runtime::msg::ImuSample) → [`Estimator`] →
//! [`StateEstimate`](incline_runtime::msg::StateEstimate) at IMU rate → controller. The
//! estimator process (`incline up`) and the in-process `incline sim` both wrap this
//! library; it reads no clock, does no IO and does not allocate after construction.
//!
//! - [`EstimatorMode::Eskf`]: a 15-state error-state Kalman filter (δp, δv, δθ, δb_g,
//!   δb_a; attitude error in the body frame) on a delayed horizon, as PX4's EKF2:
//!   - every IMU sample is buffered ([`HISTORY_CAPACITY`]) and moves the output
//!     predictor (nominal state only) to its sample time: the estimate at IMU rate;
//!   - a mocap frame moves the filter's horizon up to its capture time through the
//!     buffer (nominal per sample, covariance once per chunk, block-sparse), corrects
//!     it there, and the output predictor re-integrates the buffer from it;
//!   - without mocap the horizon follows when the buffer is full;
//!   - innovations are chi-square gated; non-finite and out-of-range inputs are
//!     dropped and counted ([`EstimatorCounters`]); after `mocap_timeout_s` without a
//!     correction the estimate is flagged `degraded`;
//!   - `covariance_diag` is the filter's, at the horizon (one mocap latency plus at
//!     most one frame period behind the estimate's time while mocap flows).
//! - [`EstimatorMode::Differentiation`]: the paper's own estimator (Tognon et al.,
//!   IROS 2016, Sec. VI) for comparison: mocap position and attitude, velocity by
//!   filtered numerical differentiation, rate from the gyro.
//! - Tether outputs ([`tether`]): link angles φ, δ and rates (docs/design.md §1, §4
//!   `J_q`), a taut flag with hysteresis, and the tension
//!   `f̂_L = −d·(m R (a_m − b_a) + f_R z_R)` from the translational dynamics of
//!   docs/design.md §2, low-pass filtered; [`Estimator::tension_valid`] is false while
//!   slack or when a force it does not explain acts (ground contact).
//! - Cost (`examples/estimator_cost.rs`, callgrind): per IMU sample ≈ 1.2 k
//!   instructions (`on_imu`) + 0.2 k (`estimate`), per mocap frame ≈ 14.9 k.

mod eskf;
mod estimator;
pub mod params;
pub mod tether;

pub use eskf::HISTORY_CAPACITY;
pub use estimator::{Estimator, EstimatorCounters};
pub use incline_runtime::ParamError;
pub use params::{EstimatorMode, EstimatorParams, ParamsError, TetherModel};
