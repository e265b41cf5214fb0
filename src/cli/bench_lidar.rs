//! `planecal bench lidar`: decoding throughput on one core, capture bytes → scan → xyz, for the
//! shared 128×1024 RNG19 capture and the 32×1024 LEGACY one, looped in memory.
//!
//! The 128-beam captures are decoded twice: with every channel (what the SDK decodes) and with
//! the channels the board detector uses (range, reflectivity; see `ouster::scan::Channels`).
//!
//! Printed: frames/s, the ratio to the sensor's real-time frame rate, and the ratio to the vendor
//! SDK's rate measured on the same 2-core machine for the 128-beam captures (~550–750 frames/s,
//! taken as 650).

use anyhow::{Context, bail};
use ouster::capture::CaptureReader;
use ouster::meta::SensorInfo;
use ouster::scan::{Channels, DatagramKind, ScanBatcher, classify};
use ouster::xyz::XyzLut;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The vendor SDK's decode rate of the shared 128-beam captures on this machine, frames/s.
const SDK_REFERENCE_FRAMES_PER_S: f64 = 650.0;

/// Arguments of `planecal bench lidar`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Folder with the shared Ouster captures (default: ../shared/data/ouster/pcaps, else
    /// /work/shared/data/ouster/pcaps).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Seconds to run each case.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Run only the cases whose name contains this text (e.g. under callgrind).
    #[arg(long)]
    pub only: Option<String>,
}

fn data_dir(args: &Args) -> PathBuf {
    if let Some(d) = &args.data {
        return d.clone();
    }
    let local = PathBuf::from("../shared/data/ouster/pcaps");
    if local.is_dir() {
        local
    } else {
        PathBuf::from("/work/shared/data/ouster/pcaps")
    }
}

/// CPU time of the calling thread, ns, from `/proc/thread-self/schedstat` (Linux); `None`
/// elsewhere. The machine is shared, so wall time alone would measure the other tenants.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

struct Case {
    name: &'static str,
    /// Channels decoded: all (as the SDK), or the detector's (range, reflectivity).
    channels: Channels,
    pcap: &'static str,
    meta: &'static str,
}

#[allow(clippy::print_stdout)] // The benchmark's report is its output.
fn run_case(dir: &std::path::Path, case: &Case, seconds: f64) -> anyhow::Result<()> {
    let info = SensorInfo::from_path(&dir.join(case.meta))
        .with_context(|| format!("reading metadata {}", case.meta))?;
    let bytes =
        std::fs::read(dir.join(case.pcap)).with_context(|| format!("reading {}", case.pcap))?;
    let mut batcher = ScanBatcher::with_channels(&info, case.channels)?;
    let lut = XyzLut::new(&info);
    let mut scan = batcher.new_scan();
    let mut xyz = [Vec::new(), Vec::new(), Vec::new()];
    let budget = Duration::from_secs_f64(seconds.max(0.1));
    let start = Instant::now();
    let cpu_start = thread_cpu_ns();
    let mut frames = 0u64;
    let mut passes = 0u64;
    let mut checksum = 0.0f64;
    // One pass = the whole capture (parse pcap records, reassemble, classify, batch, xyz).
    // Frame ids repeat on every pass; the batcher sees the wrap as a new frame each time.
    while start.elapsed() < budget {
        let mut reader = CaptureReader::from_bytes_with(case.pcap, &bytes, Default::default())?;
        while let Some(d) = reader.next()? {
            if classify(&info, Some(batcher.format()), d.dst.port(), d.payload.len())
                != DatagramKind::Lidar
            {
                continue;
            }
            if let Ok(true) = batcher.push(d.payload, d.host_time_ns, &mut scan) {
                lut.cartesian_f32(&scan.range, &mut xyz);
                checksum += f64::from(xyz[0].get(scan.width).copied().unwrap_or(0.0));
                frames += 1;
            }
        }
        while batcher.flush(&mut scan) {
            lut.cartesian_f32(&scan.range, &mut xyz);
            frames += 1;
        }
        batcher.reset();
        passes += 1;
    }
    let wall = start.elapsed().as_secs_f64();
    let cpu = match (cpu_start, thread_cpu_ns()) {
        (Some(a), Some(b)) if b > a => Some((b - a) as f64 * 1e-9),
        _ => None,
    };
    if frames == 0 {
        bail!("{}: no frames decoded", case.name);
    }
    // Frames per second of CPU time on one core (wall time shown too: on a shared machine the
    // thread gets only part of a core).
    let secs = cpu.unwrap_or(wall);
    let fps = frames as f64 / secs;
    let st = batcher.stats();
    println!(
        "{:<44} {:>4}x{:<5} {:>9.0} frames/s  {:>7.3} ms/frame  {:>6.0}x real time ({} Hz)  {:>5.2}x SDK  \
         [{} frames, {} passes, {} packets, {} dropped dup; cpu {:.2} s of wall {:.2} s] (checksum {checksum:.3})",
        case.name,
        info.pixels_per_column,
        info.columns_per_frame,
        fps,
        1e3 / fps,
        fps / f64::from(info.frequency_hz.max(1)),
        info.frequency_hz,
        fps / SDK_REFERENCE_FRAMES_PER_S,
        frames,
        passes,
        st.lidar_packets,
        st.dropped_duplicate,
        secs,
        wall,
    );
    Ok(())
}

/// Runs the benchmark.
#[allow(clippy::print_stdout)] // The benchmark's report is its output.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let dir = data_dir(args);
    let rng19 = |name, channels| Case {
        name,
        channels,
        pcap: "OS-2-128-U1_v2.3.0_1024x10.pcap",
        meta: "OS-2-128-U1_v2.3.0_1024x10.json",
    };
    let rng15 = |name, channels| Case {
        name,
        channels,
        pcap: "OS-1-128_v2.3.0_1024x10_lb_n3.pcap",
        meta: "OS-1-128_v2.3.0_1024x10.json",
    };
    let cases = [
        rng19(
            "RNG19 single (OS-2-128 fw 2.3), all channels",
            Channels::ALL,
        ),
        rng19(
            "RNG19 single, range+reflectivity (detector)",
            Channels::RANGE_REFLECTIVITY,
        ),
        rng15("RNG15 low rate (OS-1-128 fw 2.3), all", Channels::ALL),
        rng15(
            "RNG15 low rate, range+reflectivity",
            Channels::RANGE_REFLECTIVITY,
        ),
        Case {
            name: "LEGACY (OS-1-32 fw 2.1), all channels",
            channels: Channels::ALL,
            pcap: "OS-1-32-G_v2.1.1_1024x10.pcap",
            meta: "OS-1-32-G_v2.1.1_1024x10.json",
        },
    ];
    println!(
        "one core (frames per CPU-second of the decoding thread), capture in memory → scan → xyz (f32); SDK reference {SDK_REFERENCE_FRAMES_PER_S} frames/s \
         for 128-beam captures on this machine"
    );
    for c in &cases {
        if args.only.as_deref().is_some_and(|o| !c.name.contains(o)) {
            continue;
        }
        run_case(&dir, c, args.seconds)?;
    }
    Ok(())
}
