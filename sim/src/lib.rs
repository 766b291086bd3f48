//! The simulated plant of incline (SPEC §2).
