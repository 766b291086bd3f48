//! Compute cost of the 500 Hz controller step and of one physics step, on the
//! default landing (plant in the loop, true state). Prints one JSON object.
//!
//! `step_cost [--no-timing]`: with `--no-timing` no clock is read, for
//! `valgrind --tool=callgrind --toggle-collect=...` instruction counts.

use incline::config::Config;
use incline_controller::allocation::Allocator;
use incline_controller::mission::tethered_hover;
use incline_controller::{Controller, Scenario, VehicleState};
use incline_sim::{Plant, PlantParams, PlantState};
use nalgebra::{UnitQuaternion, Vector3};
use std::hint::black_box;
use std::time::Instant;

fn percentile(sorted: &[u64], p: f64) -> u64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let timing = !std::env::args().any(|a| a == "--no-timing");
    let cfg = Config::default();
    let point = Vector3::from(cfg.landing.point_m);
    let mut ctl = Controller::new(
        &cfg.vehicle,
        &cfg.slope,
        &cfg.tether,
        &cfg.landing,
        &cfg.controller,
        Scenario::Landing,
    )
    .expect("controller");
    let a = ctl.analysis().clone();
    let yaw = ctl.hover_output()[3];
    let (_, pos, r, thrust) = tethered_hover(
        ctl.model(),
        cfg.landing.hover_elevation_deg.to_radians(),
        cfg.landing.hover_tension_n,
        yaw,
    );
    let speeds = Allocator::new(&cfg.vehicle)
        .allocate(thrust, &Vector3::zeros())
        .rotor_speed_radps;
    let params = PlantParams {
        vehicle: cfg.vehicle.clone(),
        slope: cfg.slope.clone(),
        tether: cfg.tether.clone(),
        physics: cfg.sim.physics.clone(),
        anchor_world_m: a.anchor_world_m,
        plane_point_world_m: point,
        tethered: true,
    };
    let mut plant = Plant::new(
        params,
        PlantState::at_rest(pos, UnitQuaternion::from_matrix(&r), speeds),
    );
    let substeps = (cfg.sim.control_period_s / cfg.sim.physics.dt_s).round() as usize;
    // The landing: 1 s hover, 8 s spline, settle.
    let steps = 4500usize;
    let mut ctl_ns = Vec::with_capacity(steps);
    let mut plant_ns = Vec::with_capacity(steps);
    for k in 0..steps {
        let s = &plant.state;
        let state = VehicleState {
            t_s: k as f64 * cfg.sim.control_period_s,
            pos_world_m: s.pos_world_m,
            vel_world_mps: s.vel_world_mps,
            world_from_body: *s.world_from_body.to_rotation_matrix().matrix(),
            rate_body_radps: s.rate_body_radps,
        };
        let out = if timing {
            let t0 = Instant::now();
            let out = ctl.step(black_box(&state));
            ctl_ns.push(t0.elapsed().as_nanos() as u64);
            out
        } else {
            ctl.step(black_box(&state))
        };
        let t0 = timing.then(Instant::now);
        for _ in 0..substeps {
            plant.step(black_box(&out.rotor_speed_radps), out.armed);
        }
        if let Some(t0) = t0 {
            plant_ns.push(t0.elapsed().as_nanos() as u64 / substeps as u64);
        }
    }
    // The clock's own cost, measured the same way: the baseline.
    let mut clock_ns = Vec::with_capacity(steps);
    if timing {
        for _ in 0..steps {
            let t0 = Instant::now();
            clock_ns.push(black_box(t0).elapsed().as_nanos() as u64);
        }
    }
    ctl_ns.sort_unstable();
    plant_ns.sort_unstable();
    clock_ns.sort_unstable();
    let summary = |v: &[u64]| {
        if v.is_empty() {
            serde_json::Value::Null
        } else {
            serde_json::json!({"p50": percentile(v, 0.5), "p99": percentile(v, 0.99), "max": v[v.len() - 1]})
        }
    };
    let out = serde_json::json!({
        "controller_steps": steps,
        "physics_steps": steps * substeps,
        "final_phase": ctl.phase().name(),
        "controller_step_ns": summary(&ctl_ns),
        "physics_step_ns": summary(&plant_ns),
        "clock_read_ns": summary(&clock_ns),
    });
    println!("{out}");
}
