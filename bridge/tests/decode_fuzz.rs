//! The decode path against garbage: random bytes, truncations, bit flips, wrong CRCs,
//! valid frames buried in garbage. Nothing may panic, every rejected candidate is
//! counted, every byte is either part of an accepted frame or counted as skipped, and
//! valid frames are still found.
//!
//! The normal suite runs a few thousand cases; the 1 M-input run is
//! `cargo test -p incline-bridge --release --test decode_fuzz -- --ignored --nocapture`.

mod common;

use incline_bridge::codec::{self, Decoder, Encoder, SigningKey, MAX_FRAME_LEN};
use incline_bridge::link::{Bridge, BridgeParams};
use incline_bridge::standin::{StandIn, StandInParams};
use proptest::prelude::*;
use rand::{Rng, RngCore, SeedableRng};

fn valid_frames() -> Vec<Vec<u8>> {
    let mut v: Vec<Vec<u8>> = common::unsigned_cases()
        .into_iter()
        .map(|c| c.bytes)
        .collect();
    v.extend(common::signed_cases().into_iter().map(|c| c.bytes));
    v
}

/// Decodes and checks the byte accounting; returns (end, length, frame) of each
/// accepted frame.
fn decode_checked(dec: &mut Decoder, bytes: &[u8]) -> Vec<(usize, usize, codec::Frame)> {
    let before = *dec.stats();
    let mut frames = Vec::new();
    let mut it = dec.frames(bytes);
    while let Some(f) = it.next() {
        frames.push((it.consumed(), it.last_frame_len(), f));
    }
    assert_eq!(it.consumed(), bytes.len());
    let after = *dec.stats();
    let accepted_bytes: usize = frames.iter().map(|(_, len, _)| len).sum();
    assert_eq!(
        (after.bytes_skipped - before.bytes_skipped) as usize + accepted_bytes,
        bytes.len(),
        "every byte is accepted or skipped"
    );
    assert_eq!((after.frames_ok - before.frames_ok) as usize, frames.len());
    frames
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, rng_seed: proptest::test_runner::RngSeed::Fixed(7), ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic_and_are_all_accounted(bytes in proptest::collection::vec(any::<u8>(), 0..700)) {
        let mut dec = Decoder::new();
        decode_checked(&mut dec, &bytes);
        let mut keyed = Decoder::new().with_signing(SigningKey::new([3; 32]));
        decode_checked(&mut keyed, &bytes);
        // The state machines take it too.
        let mut b = Bridge::new(BridgeParams::default());
        b.on_datagram(0, &bytes, |_| {});
        b.tick(1);
        let mut s = StandIn::new(StandInParams::default());
        s.on_datagram(0, &bytes);
        s.tick(1);
    }

    #[test]
    fn random_bytes_after_a_marker_are_rejected_and_counted(tail in proptest::collection::vec(any::<u8>(), 0..300)) {
        let mut bytes = vec![0xFD];
        bytes.extend(&tail);
        let mut dec = Decoder::new();
        let n = decode_checked(&mut dec, &bytes).len();
        // A random candidate essentially never passes a 16-bit CRC on a known id.
        prop_assert!(n > 0 || dec.stats().malformed() >= 1);
    }

    #[test]
    fn valid_frames_in_garbage_are_all_found(
        picks in proptest::collection::vec(0usize..20, 1..6),
        garbage in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..60), 6),
    ) {
        let frames = valid_frames();
        let mut bytes = Vec::new();
        let mut expected = Vec::new();
        for (i, p) in picks.iter().enumerate() {
            bytes.extend(&garbage[i]);
            bytes.extend(&frames[*p]);
            expected.push(frames[*p].clone());
        }
        bytes.extend(&garbage[5]);
        let mut dec = Decoder::new();
        let found = decode_checked(&mut dec, &bytes);
        let found_bytes: Vec<Vec<u8>> = found.iter().map(|(end, len, _)| bytes[end - len..*end].to_vec()).collect();
        prop_assert_eq!(found_bytes, expected);
    }

    #[test]
    fn any_single_bit_flip_is_rejected(pick in 0usize..20, bit in 0usize..(8 * 60)) {
        let mut frame = valid_frames()[pick].clone();
        let bit = bit % (8 * frame.len());
        frame[bit / 8] ^= 1 << (bit % 8);
        let mut dec = Decoder::new().with_signing(SigningKey::new(common::KEY));
        let signed = pick >= 10;
        let found = decode_checked(&mut dec, &frame);
        if signed {
            prop_assert!(found.is_empty());
        } else {
            // Unsigned frames are refused by the keyed decoder anyway; check CRC alone.
            let mut plain = Decoder::new();
            prop_assert!(decode_checked(&mut plain, &frame).is_empty());
            prop_assert!(plain.stats().malformed() >= 1);
        }
        prop_assert!(dec.stats().malformed() >= 1);
    }

    #[test]
    fn every_truncation_is_rejected(pick in 0usize..20, cut in 1usize..300) {
        let frame = valid_frames()[pick].clone();
        let cut = cut % frame.len();
        let mut dec = Decoder::new();
        prop_assert!(decode_checked(&mut dec, &frame[..cut]).is_empty());
        if cut > 0 {
            prop_assert!(dec.stats().truncated >= 1);
        }
    }

    #[test]
    fn a_wrong_crc_is_counted_as_such(pick in 0usize..10, delta in 1u16..u16::MAX) {
        let mut frame = valid_frames()[pick].clone();
        let at = frame.len() - 2;
        let crc = u16::from_le_bytes([frame[at], frame[at + 1]]).wrapping_add(delta);
        frame[at..].copy_from_slice(&crc.to_le_bytes());
        let mut dec = Decoder::new();
        prop_assert!(decode_checked(&mut dec, &frame).is_empty());
        prop_assert_eq!(dec.stats().bad_crc, 1);
    }
}

/// One input of the large run: random, a mutated valid stream, or a truncated one.
fn make_input(rng: &mut rand_chacha::ChaCha8Rng, frames: &[Vec<u8>], buf: &mut Vec<u8>) {
    buf.clear();
    match rng.random_range(0..4) {
        0 => {
            let n = rng.random_range(0..512);
            buf.resize(n, 0);
            rng.fill_bytes(buf);
        }
        1 | 2 => {
            for _ in 0..rng.random_range(1..5) {
                buf.extend(&frames[rng.random_range(0..frames.len())]);
            }
            for _ in 0..rng.random_range(0..4) {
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

fn run_many(n: usize) -> (codec::DecodeStats, u64) {
    let frames = valid_frames();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x1ca11e);
    let mut dec = Decoder::new();
    let mut buf = Vec::with_capacity(2048);
    let mut accepted = 0u64;
    for _ in 0..n {
        make_input(&mut rng, &frames, &mut buf);
        accepted += dec.frames(&buf).count() as u64;
    }
    (*dec.stats(), accepted)
}

#[test]
fn twenty_thousand_mixed_inputs_are_counted() {
    let (stats, accepted) = run_many(20_000);
    assert_eq!(stats.frames_ok, accepted);
    assert!(stats.bad_crc > 0 && stats.truncated > 0 && stats.bad_magic > 0);
    assert!(accepted > 0);
}

#[test]
#[ignore = "1 M inputs: run with --release -- --ignored"]
fn one_million_mixed_inputs_never_panic() {
    let n = 1_000_000;
    let t0 = std::time::Instant::now();
    let (stats, accepted) = run_many(n);
    let dt = t0.elapsed();
    eprintln!("{n} inputs in {dt:?}: accepted {accepted} frames, {stats:?}");
    assert_eq!(stats.frames_ok, accepted);
}

#[test]
fn frames_signed_with_another_key_or_replayed_are_counted() {
    let mut enc = Encoder::new(1, 1).with_signing(SigningKey::new([9; 32]), 0);
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = enc
        .encode(&codec::heartbeat_onboard(), 10, &mut buf)
        .unwrap();
    let mut right = Decoder::new().with_signing(SigningKey::new([9; 32]));
    let mut wrong = Decoder::new().with_signing(SigningKey::new([8; 32]));
    for _ in 0..3 {
        right.frames(&buf[..n]).count();
        wrong.frames(&buf[..n]).count();
    }
    assert_eq!(
        (right.stats().frames_ok, right.stats().stale_timestamp),
        (1, 2)
    );
    assert_eq!(
        (wrong.stats().frames_ok, wrong.stats().bad_signature),
        (0, 3)
    );
}
