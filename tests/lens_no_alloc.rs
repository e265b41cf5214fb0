//! The lens models are the estimators' inner loop: project, project_with_jacobian and unproject
//! must not allocate. A counting global allocator (this test binary only) checks it.

use nalgebra::{Vector2, Vector3};
use planecal::camera::{CameraModel, Projection};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn projection_functions_do_not_allocate() {
    let models = [
        CameraModel::plumb_bob(
            640,
            480,
            536.0,
            536.0,
            342.0,
            235.0,
            [-0.27, -0.04, 0.002, -0.0003, 0.24],
        )
        .unwrap(),
        CameraModel::rational_polynomial(
            1280,
            800,
            620.0,
            620.0,
            641.0,
            399.0,
            [1.8, 0.6, 0.0007, -0.0004, 0.01, 2.2, 1.1, 0.09],
        )
        .unwrap(),
        CameraModel::equidistant(
            1920,
            1208,
            1177.0,
            1178.0,
            962.0,
            613.0,
            [-0.054, -0.078, 0.096, -0.052],
        )
        .unwrap(),
    ];
    let points: Vec<Vector3<f64>> = (0..100)
        .map(|i| {
            let a = f64::from(i) * 0.0628;
            Vector3::new(0.4 * a.cos(), 0.3 * a.sin(), 1.0 + 0.01 * f64::from(i))
        })
        .collect();
    let pixels: Vec<Vector2<f64>> = (0..100)
        .map(|i| Vector2::new(20.0 + 6.0 * f64::from(i), 10.0 + 4.0 * f64::from(i)))
        .collect();
    let mut sink = 0.0;
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for m in &models {
        for p in &points {
            sink += m.project(p).map_or(0.0, |u| u.x);
            sink += m
                .project_with_jacobian(p)
                .map_or(0.0, |(u, j)| u.y + j[(0, 0)]);
        }
        for u in &pixels {
            sink += m.unproject(u).map_or(0.0, |r| r.z);
        }
        // Errors too: a pixel far outside does not unproject, without allocating.
        sink += m.unproject(&Vector2::new(1e9, 1e9)).map_or(1.0, |r| r.z);
    }
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(sink.is_finite());
    assert_eq!(
        after - before,
        0,
        "{} allocations in the lens models",
        after - before
    );
}
