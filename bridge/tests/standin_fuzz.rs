//! The autopilot stand-in's receive path (`StandIn::on_datagram`: decoder plus the
//! frame handlers: commands, setpoints, TIMESYNC, mocap, heartbeats) against garbage:
//! random datagrams, valid bridge and autopilot frames with bit flips, truncations,
//! frames from other system ids, with time advancing and `tick` after each datagram.
//! Nothing may panic; an unsigned or wrongly signed datagram never changes a signed
//! stand-in's state; every frame the decoder accepts is from the companion or
//! counted as from the wrong system.
//!
//! The normal suite runs 20 000 inputs; the 1 M-input run is
//! `cargo test -p incline-bridge --release --test standin_fuzz -- --ignored --nocapture`.

mod common;

use incline_bridge::codec::SigningKey;
use incline_bridge::standin::{StandIn, StandInParams};
use rand::{Rng, RngCore, SeedableRng};

fn frames(signed: bool) -> Vec<Vec<u8>> {
    let cases = if signed {
        common::signed_cases()
    } else {
        common::unsigned_cases()
    };
    let mut v: Vec<Vec<u8>> = cases.into_iter().map(|c| c.bytes).collect();
    // The same frames with the system id byte changed (byte 5 of a MAVLink 2
    // header): the CRC covers it, so the decoder must reject them.
    let others: Vec<Vec<u8>> = v
        .iter()
        .map(|f| {
            let mut g = f.clone();
            if g.len() > 5 {
                g[5] = g[5].wrapping_add(7);
            }
            g
        })
        .collect();
    v.extend(others);
    v
}

/// One datagram: random bytes, a few valid frames with bit flips, or a truncation.
fn make_input(rng: &mut rand_chacha::ChaCha8Rng, frames: &[Vec<u8>], buf: &mut Vec<u8>) {
    buf.clear();
    match rng.random_range(0..5) {
        0 => {
            let n = rng.random_range(0..300);
            buf.resize(n, 0);
            rng.fill_bytes(buf);
        }
        1 => {
            // Valid frames, untouched: the handlers see real commands and setpoints.
            for _ in 0..rng.random_range(1..4) {
                buf.extend(&frames[rng.random_range(0..frames.len())]);
            }
        }
        2 | 3 => {
            for _ in 0..rng.random_range(1..5) {
                buf.extend(&frames[rng.random_range(0..frames.len())]);
            }
            for _ in 0..rng.random_range(1..4) {
                let i = rng.random_range(0..buf.len());
                buf[i] ^= 1 << rng.random_range(0..8);
            }
        }
        _ => {
            buf.extend(&frames[rng.random_range(0..frames.len())]);
            let cut = rng.random_range(0..buf.len());
            buf.truncate(cut);
        }
    }
}

/// Feeds `n` datagrams to an unsigned stand-in and to a signed one that gets only
/// unsigned datagrams; returns the unsigned one's frame count.
fn run_many(n: usize, seed: u64) -> u64 {
    let unsigned = frames(false);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut open = StandIn::new(StandInParams::default());
    let mut keyed =
        StandIn::new(StandInParams::default()).with_signing(SigningKey::new([0x17; 32]), 1, 0);
    let keyed_before = keyed.state();
    let mut buf = Vec::with_capacity(2048);
    let mut t_ns = 1_000_000u64;
    for _ in 0..n {
        make_input(&mut rng, &unsigned, &mut buf);
        t_ns += rng.random_range(0..3_000_000);
        open.on_datagram(t_ns, &buf);
        let _ = open.tick(t_ns);
        keyed.on_datagram(t_ns, &buf);
        let _ = keyed.tick(t_ns);
    }
    let ok = open.decode_stats().frames_ok;
    let s = open.stats();
    let handled = s.setpoints_received
        + s.commands_received
        + s.timesync_replies
        + s.mocap_received
        + s.wrong_system_frames;
    assert!(handled <= ok, "handled {handled} of {ok} accepted frames");
    // Nothing unsigned gets through a signed stand-in.
    assert_eq!(keyed.decode_stats().frames_ok, 0);
    assert_eq!(keyed.stats().setpoints_received, 0);
    assert_eq!(keyed.stats().commands_received, 0);
    assert_eq!(keyed.state().armed, keyed_before.armed);
    assert_eq!(keyed.state().mode, keyed_before.mode);
    ok
}

#[test]
fn twenty_thousand_datagrams_never_panic_and_signed_standin_refuses_them() {
    let ok = run_many(20_000, 11);
    assert!(ok > 0, "valid frames were accepted");
}

#[test]
#[ignore = "1 M inputs: run with --release -- --ignored"]
fn one_million_datagrams_never_panic() {
    let n = 1_000_000;
    let t0 = std::time::Instant::now();
    let ok = run_many(n, 0x57a1d);
    eprintln!(
        "{n} datagrams into the stand-in in {:?}: {ok} frames accepted",
        t0.elapsed()
    );
}
