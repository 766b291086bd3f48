//! What a real-time caller pays per message (a report, not a timed assert): a push
//! into a channel's queue with the server's drain thread running.

use incline_live::{LiveConfig, LiveServer};
use incline_runtime::msg::GroundTruth;
use std::time::{Duration, Instant};

fn encode(m: &GroundTruth, out: &mut Vec<u8>) {
    out.extend_from_slice(format!("{{\"seq\":{}}}", m.header.seq).as_bytes());
}

fn percentile(v: &mut [u64], p: f64) -> u64 {
    v.sort_unstable();
    v[((v.len() - 1) as f64 * p) as usize]
}

#[test]
fn send_never_blocks_and_reports_its_cost() {
    let live = LiveServer::start(&LiveConfig {
        addr: "127.0.0.1:0".into(),
        queue_capacity: 4096,
        ..Default::default()
    })
    .unwrap();
    let tap = live.json_channel("/truth", "t", b"{}", encode).unwrap();
    let bytes = live
        .bytes_channel("/json", "j", "jsonschema", b"{}", "json", 512)
        .unwrap();
    let msg = GroundTruth::default();
    // Hot: bursts of 1000 back-to-back sends (the drain empties between bursts).
    let mut hot = Vec::new();
    for _ in 0..20 {
        let t0 = Instant::now();
        for k in 0..1000u64 {
            tap.send(k, &msg);
        }
        hot.push(t0.elapsed().as_nanos() as u64 / 1000);
        std::thread::sleep(Duration::from_millis(5));
    }
    // Cold: one send per 2 ms, as a 500 Hz loop does.
    let mut cold = Vec::new();
    let mut cold_bytes = Vec::new();
    let payload = [b'x'; 300];
    for k in 0..500u64 {
        let t0 = Instant::now();
        tap.send(k, &msg);
        cold.push(t0.elapsed().as_nanos() as u64);
        let t0 = Instant::now();
        bytes.send(k, &payload);
        cold_bytes.push(t0.elapsed().as_nanos() as u64);
        std::thread::sleep(Duration::from_millis(2));
    }
    let stats = live.stop();
    for s in &stats {
        assert_eq!(s.dropped, 0, "{s:?}");
    }
    let truth = stats.iter().find(|s| s.topic == "/truth").unwrap();
    assert_eq!(truth.unsubscribed, 20 * 1000 + 500);
    eprintln!(
        "typed send (GroundTruth, {} B): hot {} ns/msg (median of 20 bursts of 1000); \
         cold (one per 2 ms) median {} ns, p99 {} ns",
        std::mem::size_of::<GroundTruth>(),
        percentile(&mut hot, 0.5),
        percentile(&mut cold.clone(), 0.5),
        percentile(&mut cold, 0.99)
    );
    eprintln!(
        "bytes send (300 B copy into a pooled buffer): cold median {} ns, p99 {} ns",
        percentile(&mut cold_bytes.clone(), 0.5),
        percentile(&mut cold_bytes, 0.99)
    );
}
