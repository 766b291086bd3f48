//! Rough cost of the codec per frame: encode (unsigned / signed) and decode (unsigned /
//! signed and verified) of SET_ACTUATOR_CONTROL_TARGET, and one bridge tick.
//!
//! `cargo run -p incline-bridge --release --example codec_cost`

use std::hint::black_box;
use std::time::Instant;

use incline_bridge::codec::{self, Decoder, Encoder, SigningKey, MAX_FRAME_LEN};
use incline_bridge::link::{Bridge, BridgeParams};
use incline_runtime::msg::MotorCommand;

fn per_op(n: u32, mut f: impl FnMut(u32)) -> f64 {
    for i in 0..n / 10 {
        f(i);
    }
    let t0 = Instant::now();
    for i in 0..n {
        f(i);
    }
    t0.elapsed().as_nanos() as f64 / f64::from(n)
}

fn main() {
    let n = 200_000;
    let msg = codec::actuator_control_target(123_456, 1, 1, [0.4, 0.41, 0.42, 0.43]);
    let key = SigningKey::new([7; 32]);
    let mut buf = [0u8; MAX_FRAME_LEN];

    let mut enc = Encoder::new(1, 191);
    let enc_ns = per_op(n, |_| {
        black_box(enc.encode(black_box(&msg), 0, &mut buf).unwrap());
    });
    let mut senc = Encoder::new(1, 191).with_signing(key.clone(), 0);
    let senc_ns = per_op(n, |i| {
        black_box(
            senc.encode(black_box(&msg), u64::from(i), &mut buf)
                .unwrap(),
        );
    });

    let len = Encoder::new(1, 191).encode(&msg, 0, &mut buf).unwrap();
    let frame = buf[..len].to_vec();
    let mut dec = Decoder::new();
    let dec_ns = per_op(n, |_| {
        black_box(dec.frames(black_box(&frame)).count());
    });

    // Signed frames with increasing time stamps, so that none is a replay.
    let mut senc = Encoder::new(1, 191).with_signing(key.clone(), 0);
    let signed: Vec<Vec<u8>> = (0..n + n / 10)
        .map(|i| {
            let l = senc.encode(&msg, u64::from(i) + 1, &mut buf).unwrap();
            buf[..l].to_vec()
        })
        .collect();
    let mut sdec = Decoder::new().with_signing(key);
    let mut idx = 0usize;
    let sdec_ns = per_op(n, |_| {
        black_box(sdec.frames(black_box(&signed[idx])).count());
        idx += 1;
    });
    assert_eq!(sdec.stats().malformed(), 0);

    let mut bridge = Bridge::new(BridgeParams::default());
    let cmd = MotorCommand {
        rotor_speed_radps: [400.0; 4],
        armed: 1,
        ..MotorCommand::default()
    };
    let tick_ns = per_op(n, |i| {
        let t = u64::from(i) * 2_000_000;
        bridge.on_motor_command(t, &cmd);
        black_box(bridge.tick(t).len());
    });

    println!(
        "SET_ACTUATOR_CONTROL_TARGET ({len} B unsigned, {} B signed), ns per frame:",
        len + 13
    );
    println!("  encode unsigned   {enc_ns:8.0}");
    println!("  encode signed     {senc_ns:8.0}");
    println!("  decode unsigned   {dec_ns:8.0}");
    println!("  decode + verify   {sdec_ns:8.0}");
    println!("  bridge cmd + tick {tick_ns:8.0}");
}
