//! Arbitrary bytes into the packet parser and the scan batcher. The first byte picks one of the
//! shared sensors' metadata (six profiles, both header types, a column window); the rest is
//! cut into packet-sized datagrams and fed in order, then whole, then flushed.
#![no_main]

#[path = "common.rs"]
mod common;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&sel, payload)) = data.split_first() else {
        return;
    };
    let n = common::infos().len().max(1);
    common::with_batcher(usize::from(sel) % n, |_, batcher, scan| {
        let fmt = batcher.format().clone();
        if let Ok(p) = fmt.parse_unchecked_ids(payload) {
            for c in p.columns() {
                let _ = (
                    c.timestamp_ns(),
                    c.measurement_id(),
                    c.is_valid(),
                    c.pixel(0),
                );
            }
            let _ = (
                p.frame_id(),
                p.serial(),
                p.init_id(),
                p.check_crc(),
                p.shot_limiting(),
            );
        }
        for chunk in payload.chunks(fmt.packet_bytes.max(1)) {
            let _ = batcher.push(chunk, 0, scan);
        }
        let _ = batcher.push(payload, 1, scan);
        while batcher.flush(scan) {}
    });
});
