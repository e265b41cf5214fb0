//! Arbitrary bytes into the packet parser and the scan batcher. The first byte picks one of the
//! shared sensors' metadata (six profiles, both header types, a column window); the rest is
//! the datagram, fed twice so a frame can finish.
#![no_main]

#[path = "common.rs"]
mod common;

use libfuzzer_sys::fuzz_target;
use ouster::scan::ScanBatcher;

fuzz_target!(|data: &[u8]| {
    let infos = common::infos();
    let Some((&sel, payload)) = data.split_first() else {
        return;
    };
    let Some(info) = infos.get(usize::from(sel) % infos.len().max(1)) else {
        return;
    };
    let Ok(mut batcher) = ScanBatcher::new(info) else {
        return;
    };
    let fmt = batcher.format().clone();
    if let Ok(p) = fmt.parse_unchecked_ids(payload) {
        for c in p.columns() {
            let _ = (c.timestamp_ns(), c.measurement_id(), c.is_valid(), c.pixel(0));
        }
        let _ = (p.frame_id(), p.serial(), p.init_id(), p.check_crc(), p.shot_limiting());
    }
    let mut scan = batcher.new_scan();
    // Split the input into packet-sized pieces: several packets, possibly of several frames.
    for chunk in payload.chunks(fmt.packet_bytes.max(1)) {
        let _ = batcher.push(chunk, 0, &mut scan);
    }
    let _ = batcher.push(payload, 1, &mut scan);
    while batcher.flush(&mut scan) {}
});
