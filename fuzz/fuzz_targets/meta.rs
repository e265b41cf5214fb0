//! Arbitrary text as Ouster sensor metadata JSON (`SensorInfo::from_json_str`, both layouts), then
//! the scan batcher a valid metadata sizes (its packet format and scan buffers come from the
//! metadata's columns, beams and profile).
#![no_main]

use libfuzzer_sys::fuzz_target;
use ouster::meta::SensorInfo;
use ouster::scan::ScanBatcher;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(info) = SensorInfo::from_json_str(text) {
        if let Ok(batcher) = ScanBatcher::new(&info) {
            let _ = batcher.new_scan();
        }
    }
});
