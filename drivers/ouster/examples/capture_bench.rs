//! Capture reader throughput: `cargo run --release -p ouster --example capture_bench [frames]`.
#![allow(clippy::print_stdout)]

use ouster::capture::bench::{
    DATAGRAMS_PER_FRAME, ReaderBench, bench_reader, bench_reader_file, synthetic_capture,
};
use ouster::capture::writer::DEFAULT_MTU_BYTES;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let frames: usize = std::env::args()
        .nth(1)
        .map(|a| a.parse())
        .transpose()?
        .unwrap_or(100);
    let capture = synthetic_capture(frames, DEFAULT_MTU_BYTES)?;
    let r = bench_reader(&capture, 5)?;
    assert_eq!(r.datagrams as usize, frames * DATAGRAMS_PER_FRAME);
    println!(
        "capture reader: {} frames of 128x1024 ({} datagrams, {:.1} MB capture, MTU {DEFAULT_MTU_BYTES}, 17 fragments each)",
        frames,
        r.datagrams,
        r.capture_bytes as f64 / 1e6
    );
    report("in memory", &r);
    let path = std::env::temp_dir().join(format!("capture_bench_{}.pcap", std::process::id()));
    std::fs::write(&path, &capture)?;
    let f = bench_reader_file(&path, &capture, 5);
    std::fs::remove_file(&path)?;
    let f = f?;
    assert_eq!(f.datagrams, r.datagrams);
    report("streamed from a file (page cache)", &f);
    Ok(())
}

fn report(what: &str, r: &ReaderBench) {
    println!(
        "  {what}, best of 5: {:.1} ms = {:.0} datagrams/s, {:.0} MB/s payload, {:.0} frames/s ({:.0}x real time at 10 Hz)",
        r.reader.as_secs_f64() * 1e3,
        r.datagrams_per_s(),
        r.payload_mb_per_s(),
        r.frames_per_s(),
        r.real_time_ratio()
    );
    if let (Some(cpu), Some(per_cpu_s)) = (r.reader_cpu, r.frames_per_cpu_s()) {
        println!(
            "    CPU time of the reading thread: {:.1} ms = {per_cpu_s:.0} frames per CPU-second",
            cpu.as_secs_f64() * 1e3
        );
    }
    println!(
        "    reference memcpy of the capture: {:.1} ms; reader / memcpy = {:.2}",
        r.memcpy.as_secs_f64() * 1e3,
        r.memcpy_ratio()
    );
}
