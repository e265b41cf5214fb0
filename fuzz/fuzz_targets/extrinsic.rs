//! Arbitrary text as `extrinsic.json`, read the way `read_extrinsic` reads it (serde_json, then
//! `Extrinsic::validate`), then what the boot check and `planecal status` derive from a valid one.
#![no_main]

use libfuzzer_sys::fuzz_target;
use planecal::output::extrinsic::Extrinsic;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(ex) = serde_json::from_str::<Extrinsic>(text) else {
        return;
    };
    if ex.validate(Path::new("/fuzz/extrinsic.json")).is_ok() {
        let _ = ex.camera_from_lidar();
        let _ = ex.covariance_matrix();
        let _ = ex.uncertainty();
        let _ = ex.to_json();
    }
});
