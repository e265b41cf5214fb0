//! Arbitrary bytes as a whole capture file through the capture reader (pcap/pcapng, link layers,
//! IPv4 reassembly) into the batcher, with every shared sensor's metadata.
#![no_main]

#[path = "common.rs"]
mod common;

use libfuzzer_sys::fuzz_target;
use ouster::capture::CaptureReader;
use ouster::scan::{DatagramKind, ScanBatcher, classify};

fuzz_target!(|data: &[u8]| {
    let infos = common::infos();
    // Pick the metadata by the capture's length, so every input decodes with one sensor.
    let Some(info) = infos.get(data.len() % infos.len().max(1)) else {
        return;
    };
    let Ok(mut batcher) = ScanBatcher::new(info) else {
        return;
    };
    let mut scan = batcher.new_scan();
    let Ok(mut reader) = CaptureReader::from_bytes(data) else {
        return;
    };
    let mut n = 0u32;
    while let Ok(Some(d)) = reader.next() {
        n += 1;
        if n > 100_000 {
            break;
        }
        if classify(info, Some(batcher.format()), d.dst.port(), d.payload.len()) == DatagramKind::Lidar {
            let _ = batcher.push(d.payload, d.host_time_ns, &mut scan);
        }
    }
    while batcher.flush(&mut scan) {}
});
