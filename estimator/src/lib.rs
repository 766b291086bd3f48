//! State estimation for incline: 120 Hz motion capture fused with the IMU.
