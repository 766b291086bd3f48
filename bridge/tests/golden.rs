//! Golden frames: the bytes of every message we send, from fixed inputs, stored in
//! tests/golden/*.hex. Regenerate deliberately with
//! `BLESS=1 cargo test -p incline-bridge --test golden` and review the diff.

mod common;

use std::path::PathBuf;

use common::{from_hex, signed_cases, to_hex, unsigned_cases, Case};
use incline_bridge::codec::{Decoder, Signature, SigningKey};

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

fn check_or_bless(cases: &[Case]) {
    let bless = std::env::var_os("BLESS").is_some_and(|v| v == "1");
    let mut mismatches = Vec::new();
    for c in cases {
        let path = golden_dir().join(format!("{}.hex", c.name));
        let hex = to_hex(&c.bytes);
        if bless {
            std::fs::create_dir_all(golden_dir()).unwrap();
            std::fs::write(&path, format!("{hex}\n")).unwrap();
            continue;
        }
        match std::fs::read_to_string(&path) {
            Ok(stored) if stored.trim() == hex => {}
            Ok(stored) => mismatches.push(format!(
                "{}: stored {} != encoded {hex}",
                c.name,
                stored.trim()
            )),
            Err(e) => mismatches.push(format!("{}: {e}", path.display())),
        }
    }
    assert!(
        mismatches.is_empty(),
        "golden frames differ (if intended: BLESS=1 cargo test -p incline-bridge --test golden):\n{}",
        mismatches.join("\n")
    );
}

#[test]
fn encoded_frames_match_the_golden_files() {
    check_or_bless(&unsigned_cases());
}

#[test]
fn signed_frames_match_the_golden_files() {
    check_or_bless(&signed_cases());
}

#[test]
fn golden_files_decode_to_the_messages_they_were_made_from() {
    let mut plain = Decoder::new();
    for c in unsigned_cases() {
        let stored = std::fs::read_to_string(golden_dir().join(format!("{}.hex", c.name))).unwrap();
        let frames: Vec<_> = plain.frames(&from_hex(&stored)).collect();
        assert_eq!(frames.len(), 1, "{}", c.name);
        // Debug text, so that the NaN "unknown covariance" compares equal.
        assert_eq!(
            format!("{:?}", frames[0].msg),
            format!("{:?}", c.msg),
            "{}",
            c.name
        );
        assert_eq!(
            (
                frames[0].system_id,
                frames[0].component_id,
                frames[0].sequence
            ),
            (c.sysid, c.compid, c.seq)
        );
    }
    let mut keyed = Decoder::new().with_signing(SigningKey::new(common::KEY));
    for c in signed_cases() {
        let stored = std::fs::read_to_string(golden_dir().join(format!("{}.hex", c.name))).unwrap();
        let frames: Vec<_> = keyed.frames(&from_hex(&stored)).collect();
        assert_eq!(frames.len(), 1, "{}", c.name);
        assert!(matches!(
            frames[0].signature,
            Signature::Verified {
                link_id: common::LINK_ID,
                ..
            }
        ));
    }
    assert_eq!(plain.stats().malformed() + keyed.stats().malformed(), 0);
}
