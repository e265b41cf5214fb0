//! Arbitrary text as an intrinsics file (flat, ROS camera_info, OpenCV FileStorage YAML), then the
//! lens model it gives projecting and unprojecting a few points (a model the parser accepted must
//! be usable without a panic).
#![no_main]

use libfuzzer_sys::fuzz_target;
use nalgebra::{Vector2, Vector3};
use planecal::camera::Projection;
use planecal::camera::intrinsics::parse_intrinsics;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(intr) = parse_intrinsics(text, "/fuzz/intrinsics.yaml") else {
        return;
    };
    let [w, h] = intr.model.image_size();
    for p in [
        Vector3::new(0.0, 0.0, 1.0),
        Vector3::new(0.3, -0.2, 1.0),
        Vector3::new(2.0, 1.0, 0.5),
    ] {
        let _ = intr.model.project(&p);
        let _ = intr.model.project_with_jacobian(&p);
    }
    for px in [
        Vector2::new(0.0, 0.0),
        Vector2::new(f64::from(w) / 2.0, f64::from(h) / 2.0),
        Vector2::new(f64::from(w), f64::from(h)),
    ] {
        let _ = intr.model.unproject(&px);
    }
});
