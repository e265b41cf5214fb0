//! The IPC hop benchmark as an opt-in run until `planecal bench pipeline` exists:
//! `cargo test --release --test ipc_bench -- --ignored --nocapture`. Prints numbers, asserts none.

// Test code: failing loudly is the point (clippy.toml allows this only inside #[test] fns).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use planecal::ipc::{Delivery, IpcConfig, bench_hop};

/// 3072 × 2048 × 1 byte: a 6 MB grey frame.
const FRAME_BYTES: usize = 3072 * 2048;
const FRAMES: usize = 500;

#[test]
#[ignore = "benchmark: run explicitly in release"]
fn ipc_hop_6mb() {
    let root = tempfile::tempdir().unwrap();
    for delivery in [Delivery::Live, Delivery::Lossless] {
        let config = IpcConfig::new(&format!("bench{}{delivery:?}", std::process::id()))
            .with_root(root.path())
            .with_delivery(delivery);
        let r = bench_hop(&config, FRAME_BYTES, FRAMES).unwrap();
        println!(
            "ipc hop {delivery:?}, {} B frame, {}/{} received: median {:.1} µs, p99 {:.1} µs, max {:.1} µs | \
             memcpy median {:.1} µs, p99 {:.1} µs | hop/memcpy = {:.3}",
            r.frame_bytes,
            r.received,
            r.sent,
            r.hop.median.as_secs_f64() * 1e6,
            r.hop.p99.as_secs_f64() * 1e6,
            r.hop.max.as_secs_f64() * 1e6,
            r.memcpy.median.as_secs_f64() * 1e6,
            r.memcpy.p99.as_secs_f64() * 1e6,
            r.ratio_to_memcpy(),
        );
    }
}
