//! The `planecal bench extract` measurement: milliseconds per scan of the extractor on simulated
//! 128 × 1024 scans, one core.

use super::extract::{ExtractConfig, Extractor};
use super::plane::SplitMix64;
use super::sim::{self, BeamModel, Scene, SceneSpec, SensorSpec};
use std::time::Instant;

/// What the benchmark measured.
#[derive(Debug, Clone)]
pub struct ExtractBench {
    /// Scans timed.
    pub scans: usize,
    /// Beams × columns of each scan.
    pub shape: (usize, usize),
    /// Median time per scan, ms.
    pub median_ms: f64,
    /// 90th percentile, ms.
    pub p90_ms: f64,
    /// Slowest, ms.
    pub max_ms: f64,
    /// Median CPU time of the extracting thread per scan, ms: on a shared machine the wall time
    /// also counts the time other processes held the core; this does not.
    pub median_cpu_ms: f64,
    /// A reference pass on the same scans: one sweep over every pixel computing its range
    /// difference to its right and lower neighbours (the least any range-image segmentation does),
    /// median ms. The ratio to it is comparable across machines.
    pub reference_ms: f64,
    /// Scans in which a board was found (of those that had one).
    pub found: usize,
}

/// Simulates `scans` scans with `beams` (for instance read from a real metadata file) and times
/// the extractor on each (after one warm-up run).
pub fn bench_extract(beams: &BeamModel, scans: usize, seed: u64) -> ExtractBench {
    let board = sim::a3_board();
    let mut rng = SplitMix64(seed);
    let mut ex = Extractor::new(&board, ExtractConfig::default());
    let mut times = Vec::with_capacity(scans);
    let mut cpu = Vec::with_capacity(scans);
    let mut refs = Vec::with_capacity(scans);
    let mut found = 0;
    for _ in 0..scans.max(1) {
        let scene = Scene::random(&SceneSpec::default(), &board, &mut rng);
        let s = sim::render(&scene, &board, beams, &SensorSpec::default(), &mut rng);
        let view = s.scan.view();
        // Warm the buffers (the first call sizes them).
        let _ = ex.extract(&view, None);
        let c0 = crate::cpu_time::thread_cpu_s() * 1e3;
        let t0 = Instant::now();
        let r = ex.extract(&view, None);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        cpu.push(crate::cpu_time::thread_cpu_s() * 1e3 - c0);
        if matches!(r, Ok(Some(_))) {
            found += 1;
        }
        let t0 = Instant::now();
        let sum = reference_pass(&s.scan.range_m, s.scan.width);
        refs.push(t0.elapsed().as_secs_f64() * 1e3);
        std::hint::black_box(sum);
    }
    let pct = |v: &mut Vec<f64>, q: f64| {
        v.sort_by(f64::total_cmp);
        let i = ((v.len() - 1) as f64 * q).round() as usize;
        v.get(i).copied().unwrap_or(f64::NAN)
    };
    ExtractBench {
        scans: times.len(),
        shape: (beams.height(), beams.width),
        median_ms: pct(&mut times, 0.5),
        p90_ms: pct(&mut times, 0.9),
        max_ms: pct(&mut times, 1.0),
        median_cpu_ms: pct(&mut cpu, 0.5),
        reference_ms: pct(&mut refs, 0.5),
        found,
    }
}

fn reference_pass(range: &[f32], width: usize) -> f32 {
    let mut acc = 0.0f32;
    for (a, b) in range.iter().zip(range.iter().skip(1)) {
        acc += (a - b).abs();
    }
    for (a, b) in range.iter().zip(range.iter().skip(width)) {
        acc += (a - b).abs();
    }
    acc
}
