//! Arbitrary bytes as a whole capture file through the capture reader (pcap/pcapng, link layers,
//! IPv4 reassembly) into the batcher, with one of the shared sensors' metadata (picked by the
//! input's length).
#![no_main]

#[path = "common.rs"]
mod common;

use libfuzzer_sys::fuzz_target;
use ouster::capture::CaptureReader;
use ouster::scan::{DatagramKind, classify};

/// Bound on datagrams per input, so one input cannot run for long.
const MAX_DATAGRAMS: u32 = 100_000;

fuzz_target!(|data: &[u8]| {
    let n = common::infos().len().max(1);
    common::with_batcher(data.len() % n, |info, batcher, scan| {
        let Ok(mut reader) = CaptureReader::from_bytes(data) else {
            return;
        };
        let mut k = 0u32;
        while let Ok(Some(d)) = reader.next() {
            k += 1;
            if k > MAX_DATAGRAMS {
                break;
            }
            let kind = classify(info, Some(batcher.format()), d.dst.port(), d.payload.len());
            if kind == DatagramKind::Lidar {
                let _ = batcher.push(d.payload, d.host_time_ns, scan);
            }
        }
        while batcher.flush(scan) {}
    });
});
