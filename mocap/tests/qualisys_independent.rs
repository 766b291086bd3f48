//! Qualisys' own Python SDK (PyPI qtm-rt) checks our QTM RT server over loopback
//! (tests/qtm_check.py): handshake, 6D parameters (body names) and streamed 6D /
//! 6D-residual frames must be exactly what we encoded. Fails, saying so, without
//! `python3 scripts/python_deps.py`.

mod common;

use std::sync::atomic::Ordering;
use std::time::Duration;

use common::*;

fn same_f32(got: f64, want: f32) -> bool {
    (want.is_nan() && got.is_nan()) || got == want as f64
}

fn qtm_rt_reads(component: &str) {
    require_module("qtm_rt", "qtm-rt==3.1.0");
    let (addr, stop, h) = serve_qtm();
    let n = 30;
    let (code, r, err) = run_python(
        &[
            script("qtm_check.py").to_str().unwrap(),
            "127.0.0.1",
            &addr.port().to_string(),
            &n.to_string(),
            component,
        ],
        Duration::from_secs(40),
    );
    stop.store(true, Ordering::Relaxed);
    let server = h.join().unwrap();
    assert_eq!(code, 0, "{r}\n{err}");
    assert_eq!(r["names"], serde_json::json!(["incline", "anchor"]));
    let frames = r["frames"].as_array().unwrap();
    assert_eq!(frames.len(), n);
    for fr in frames {
        let k = fr["frame"].as_u64().unwrap() as u32;
        assert_eq!(
            fr["timestamp"].as_i64().unwrap(),
            1_000_000 + 8333 * k as i64
        );
        assert_eq!(fr["count"], 2);
        for (g, w) in fr["bodies"].as_array().unwrap().iter().zip(qtm_bodies(k)) {
            for i in 0..3 {
                assert!(same_f32(f(&g["pos"][i]), w.pos_mm[i]), "frame {k}: {g}");
            }
            for i in 0..9 {
                assert!(
                    same_f32(f(&g["rot"][i]), w.rot_colmajor[i]),
                    "frame {k}: {g}"
                );
            }
            if component == "6dres" {
                assert!(same_f32(f(&g["res"]), w.residual_mm), "frame {k}: {g}");
            }
        }
    }
    assert_eq!(server.stats.malformed, 0);
    eprintln!(
        "qtm-rt {component}: {n} frames exact; server answered {} requests",
        server.stats.requests
    );
}

#[test]
fn qtm_rt_decodes_our_6d_stream_exactly() {
    qtm_rt_reads("6d");
}

#[test]
fn qtm_rt_decodes_our_6d_residual_stream_exactly() {
    qtm_rt_reads("6dres");
}
