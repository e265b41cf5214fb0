//! `planecal inspect lidar <capture> --meta <json>`: one JSON object per frame on stdout (the keys
//! and meanings of the shared reference files), a summary on stderr.

use anyhow::{Context, bail};
use ouster::capture::CaptureReader;
use ouster::meta::SensorInfo;
use ouster::packet::PacketError;
use ouster::scan::{DatagramKind, LidarScan, ScanBatcher, classify};
use ouster::xyz::XyzLut;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `planecal inspect lidar`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Ouster capture (pcap or pcapng).
    pub capture: PathBuf,
    /// Sensor metadata JSON, as the sensor or the vendor SDK writes it.
    #[arg(long)]
    pub meta: PathBuf,
}

fn sha256_u32le(v: &[u32]) -> String {
    let mut h = Sha256::new();
    for x in v {
        h.update(x.to_le_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn frame_json(
    scan: &LidarScan,
    info: &SensorInfo,
    lut: &XyzLut,
    destag: &mut Vec<u32>,
) -> serde_json::Value {
    LidarScan::destagger(&scan.range, scan.width, &info.pixel_shift_by_row, destag);
    let range_sum: u64 = scan.range.iter().map(|r| u64::from(*r)).sum();
    serde_json::json!({
        "frame_id": scan.frame_id,
        "complete": scan.complete,
        "valid_pixels": scan.valid_pixels(),
        "valid_columns": scan.valid_columns(),
        "range_sum_mm": range_sum,
        "range_u32le_sha256": sha256_u32le(&scan.range),
        "range_destaggered_u32le_sha256": sha256_u32le(destag),
        "xyz_sum_m": lut.sum_f64(&scan.range),
        "first_col_timestamp_ns": scan.first_valid_column_timestamp_ns(),
    })
}

/// Runs the subcommand.
pub fn run(args: &Args) -> anyhow::Result<()> {
    let info = SensorInfo::from_path(&args.meta)
        .with_context(|| format!("reading metadata {}", args.meta.display()))?;
    let batcher = ScanBatcher::new(&info);
    let mut reader = CaptureReader::open(&args.capture)
        .with_context(|| format!("opening capture {}", args.capture.display()))?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();

    let mut kinds: BTreeMap<&'static str, u64> = BTreeMap::new();
    let mut foreign: BTreeMap<(u16, usize), u64> = BTreeMap::new();
    let mut lidar_ports: BTreeMap<u16, u64> = BTreeMap::new();
    let mut frames = 0u64;
    let mut first_error: Option<PacketError> = None;
    let mut destag = Vec::new();

    let (mut batcher, mut scan, lut) = match batcher {
        Ok(b) => {
            let s = b.new_scan();
            (Some(b), Some(s), Some(XyzLut::new(&info)))
        }
        Err(e) => {
            tracing::warn!(
                "{}: {e}; only IMU and zone packets can be recognised",
                args.meta.display()
            );
            (None, None, None)
        }
    };
    while let Some(d) = reader
        .next()
        .with_context(|| format!("reading capture {}", args.capture.display()))?
    {
        let kind = classify(
            &info,
            batcher.as_ref().map(|b| b.format()),
            d.dst.port(),
            d.payload.len(),
        );
        match kind {
            DatagramKind::Lidar => {
                *kinds.entry("lidar").or_default() += 1;
                *lidar_ports.entry(d.dst.port()).or_default() += 1;
                if let (Some(b), Some(s), Some(l)) = (batcher.as_mut(), scan.as_mut(), lut.as_ref())
                {
                    match b.push(d.payload, d.host_time_ns, s) {
                        Ok(true) => {
                            frames += 1;
                            writeln!(out, "{}", frame_json(s, &info, l, &mut destag))?;
                        }
                        Ok(false) => {}
                        Err(e) => {
                            first_error.get_or_insert(e);
                        }
                    }
                }
            }
            DatagramKind::Imu => *kinds.entry("imu").or_default() += 1,
            DatagramKind::ZoneMonitor => *kinds.entry("zone_monitor").or_default() += 1,
            DatagramKind::Other => {
                *foreign.entry((d.dst.port(), d.payload.len())).or_default() += 1
            }
        }
    }
    if let (Some(b), Some(s), Some(l)) = (batcher.as_mut(), scan.as_mut(), lut.as_ref()) {
        while b.flush(s) {
            frames += 1;
            writeln!(out, "{}", frame_json(s, &info, l, &mut destag))?;
        }
    }
    out.flush()?;

    let c = reader.counters();
    let st = batcher.as_ref().map(|b| b.stats()).unwrap_or_default();
    let other: u64 = foreign.values().sum();
    eprintln!(
        "{}: {} UDP datagrams ({} lidar, {} imu, {} zone monitor, {} other), {} IP fragments, \
         {} reassembly drops, {} non-UDP skipped; {} frames; lidar packets: {} batched, {} wrong size, \
         {} serial/init_id mismatch, {} bad CRC, {} duplicates dropped, {} reordered dropped",
        args.capture.display(),
        c.datagrams,
        kinds.get("lidar").copied().unwrap_or(0),
        kinds.get("imu").copied().unwrap_or(0),
        kinds.get("zone_monitor").copied().unwrap_or(0),
        other,
        c.fragments,
        c.reassembly_dropped,
        c.non_udp_skipped,
        frames,
        st.lidar_packets,
        st.size_mismatch,
        st.id_mismatch,
        st.bad_crc,
        st.dropped_duplicate,
        st.dropped_reordered,
    );
    if let Some(want) = info.udp_port_lidar {
        for (port, n) in &lidar_ports {
            if *port != want {
                eprintln!(
                    "note: {n} lidar packets arrived on UDP port {port}, not the metadata's {want}; \
                     accepted because their size and header match the metadata"
                );
            }
        }
    }
    if let Some(e) = &first_error {
        eprintln!("first rejected lidar packet: {e}");
    }

    let lidar = kinds.get("lidar").copied().unwrap_or(0);
    if lidar > 0 && batcher.is_none() {
        bail!(
            "{}: {lidar} datagrams look like lidar packets but profile {} cannot be decoded",
            args.capture.display(),
            info.udp_profile.name()
        );
    }
    if other > 0 && st.lidar_packets == 0 && lidar == 0 {
        let sizes: Vec<String> = foreign
            .keys()
            .take(4)
            .map(|(p, l)| format!("{l} bytes on port {p}"))
            .collect();
        let expect = batcher
            .as_ref()
            .map(|b| {
                format!(
                    "{}-byte {} packets",
                    b.format().packet_bytes,
                    info.udp_profile.name()
                )
            })
            .unwrap_or_else(|| "IMU or zone packets".into());
        bail!(
            "{} is not an Ouster capture for this metadata: its {other} UDP datagrams ({}) are none of \
             the expected {expect}",
            args.capture.display(),
            sizes.join(", ")
        );
    }
    if lidar > 0 && st.lidar_packets == 0 {
        bail!(
            "{}: no lidar packet matched the metadata {} ({})",
            args.capture.display(),
            args.meta.display(),
            first_error.map(|e| e.to_string()).unwrap_or_default()
        );
    }
    Ok(())
}
