//! Writes seed corpora from the shared captures: `corpus/capture/<pcap>` (whole files, trimmed to
//! 64 KiB) and `corpus/packet/<n>` (one lidar datagram each, prefixed with its metadata's index).

#[path = "common.rs"]
mod common;

use ouster::capture::CaptureReader;
use ouster::meta::SensorInfo;
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = common::pcaps_dir();
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");
    std::fs::create_dir_all(root.join("capture"))?;
    std::fs::create_dir_all(root.join("packet"))?;
    let infos = common::infos();
    let mut n = 0;
    for (pcap, meta) in common::PAIRS {
        let bytes = std::fs::read(dir.join(pcap))?;
        let cut = bytes.get(..bytes.len().min(64 * 1024)).unwrap_or(&bytes);
        std::fs::write(root.join("capture").join(pcap), cut)?;
        let info = SensorInfo::from_path(&dir.join(meta))?;
        let Some(sel) = infos.iter().position(|i| *i == info) else {
            continue;
        };
        let mut reader = CaptureReader::from_bytes(&bytes)?;
        let mut k = 0;
        while let Some(d) = reader.next()? {
            if d.payload.len() > 48 && k < 3 {
                let mut seed = vec![sel as u8];
                seed.extend_from_slice(d.payload);
                std::fs::write(root.join("packet").join(format!("{n:03}")), seed)?;
                n += 1;
                k += 1;
            }
        }
    }
    println!(
        "wrote {n} packet seeds and {} capture seeds under {}",
        common::PAIRS.len(),
        root.display()
    );
    Ok(())
}
