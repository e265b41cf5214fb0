//! The xyz lookup table: per pixel a unit direction and an offset such that
//! `xyz_m = range_m · direction + offset_m`, in the sensor frame, matching the vendor SDK's
//! `XYZLut(info, use_extrinsics=False)` (`make_xyz_lut`).
//!
//! For column `c` of `W` and row `r` (angles from the metadata, degrees → radians):
//! ```text
//! θ_e = 2π − 2π·c/W                    encoder angle of the column
//! θ_a = −azimuth[r],  φ = altitude[r]
//! d   = [cos(θ_e+θ_a)·cos φ, sin(θ_e+θ_a)·cos φ, sin φ]
//! n   = beam_to_lidar[0][3]  (or √(b03² + b23²) when beam_to_lidar[2][3] ≠ 0), mm
//! o   = [cos θ_e·b03 − d.x·n, sin θ_e·b03 − d.y·n, −d.z·n + b23], mm
//! direction = R·d,  offset = (R·o + t) · 0.001      with [R|t] = lidar_to_sensor_transform
//! ```
//! A pixel with zero range has xyz = 0 (the SDK's `cartesian`).
//!
//! The table is computed in f64 and kept in f64 and f32: the f32 path is the fast one (the board
//! pipeline and the LiDAR simulator use it; its error is below 1e-5 m at 100 m), the f64 path is
//! for checks against the SDK's f64 output.

use crate::meta::SensorInfo;

/// Millimetres to metres.
const MM_TO_M: f64 = 0.001;

/// Per-pixel directions and offsets, row-major like the scans (`pixel = row * width + col`).
#[derive(Debug, Clone, PartialEq)]
pub struct XyzLut {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    dir64: [Vec<f64>; 3],
    off64: [Vec<f64>; 3],
    dir32: [Vec<f32>; 3],
    off32: [Vec<f32>; 3],
}

impl XyzLut {
    /// The table for `info` (staggered columns: column = measurement id), sensor frame.
    pub fn new(info: &SensorInfo) -> Self {
        let w = info.columns_per_frame as usize;
        let h = info.pixels_per_column as usize;
        let b = &info.beam_to_lidar_transform;
        let t = &info.lidar_to_sensor_transform;
        let b03 = b[0][3];
        let b23 = b[2][3];
        let n = if b23 != 0.0 {
            (b03 * b03 + b23 * b23).sqrt()
        } else {
            b03
        };
        let mut dir64: [Vec<f64>; 3] = [vec![0.0; w * h], vec![0.0; w * h], vec![0.0; w * h]];
        let mut off64: [Vec<f64>; 3] = [vec![0.0; w * h], vec![0.0; w * h], vec![0.0; w * h]];
        let az_step = std::f64::consts::TAU / w.max(1) as f64;
        for r in 0..h {
            let az = -info
                .beam_azimuth_angles_deg
                .get(r)
                .copied()
                .unwrap_or(0.0)
                .to_radians();
            let alt = info
                .beam_altitude_angles_deg
                .get(r)
                .copied()
                .unwrap_or(0.0)
                .to_radians();
            let (sin_alt, cos_alt) = alt.sin_cos();
            for c in 0..w {
                let enc = std::f64::consts::TAU - c as f64 * az_step;
                let (s_ea, c_ea) = (enc + az).sin_cos();
                let (s_e, c_e) = enc.sin_cos();
                let d = [c_ea * cos_alt, s_ea * cos_alt, sin_alt];
                let o = [c_e * b03 - d[0] * n, s_e * b03 - d[1] * n, -d[2] * n + b23];
                let i = r * w + c;
                for ((dk, ok), tk) in dir64.iter_mut().zip(off64.iter_mut()).zip(t.iter()) {
                    let rot = |v: &[f64; 3]| tk[0] * v[0] + tk[1] * v[1] + tk[2] * v[2];
                    if let Some(x) = dk.get_mut(i) {
                        *x = rot(&d);
                    }
                    if let Some(x) = ok.get_mut(i) {
                        *x = (rot(&o) + tk[3]) * MM_TO_M;
                    }
                }
            }
        }
        let to32 = |v: &Vec<f64>| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
        let dir32 = [to32(&dir64[0]), to32(&dir64[1]), to32(&dir64[2])];
        let off32 = [to32(&off64[0]), to32(&off64[1]), to32(&off64[2])];
        Self {
            width: w,
            height: h,
            dir64,
            off64,
            dir32,
            off32,
        }
    }

    /// Unit direction of pixel `i` (sensor frame).
    pub fn direction(&self, i: usize) -> Option<[f64; 3]> {
        Some([
            *self.dir64[0].get(i)?,
            *self.dir64[1].get(i)?,
            *self.dir64[2].get(i)?,
        ])
    }

    /// Offset of pixel `i`, metres (sensor frame).
    pub fn offset(&self, i: usize) -> Option<[f64; 3]> {
        Some([
            *self.off64[0].get(i)?,
            *self.off64[1].get(i)?,
            *self.off64[2].get(i)?,
        ])
    }

    /// Directions as f32 planes (x, y, z), for ray casting.
    pub fn directions_f32(&self) -> [&[f32]; 3] {
        [&self.dir32[0], &self.dir32[1], &self.dir32[2]]
    }

    /// Offsets (m) as f32 planes (x, y, z).
    pub fn offsets_f32(&self) -> [&[f32]; 3] {
        [&self.off32[0], &self.off32[1], &self.off32[2]]
    }

    /// xyz (m, f32) of a staggered range image (mm) into planes `out` (each resized to the image
    /// size). Zero range gives (0, 0, 0). Written as plain loops over equal-length slices so the
    /// compiler vectorises them.
    pub fn cartesian_f32(&self, range_mm: &[u32], out: &mut [Vec<f32>; 3]) {
        let n = range_mm.len().min(self.width * self.height);
        for o in out.iter_mut() {
            // Resize only when the shape changes: every element is overwritten below.
            if o.len() != n {
                o.clear();
                o.resize(n, 0.0);
            }
        }
        let [ox, oy, oz] = out;
        cartesian_kernel(
            n,
            range_mm,
            [&self.dir32[0], &self.dir32[1], &self.dir32[2]],
            [&self.off32[0], &self.off32[1], &self.off32[2]],
            [ox, oy, oz],
        );
    }

    /// xyz (m, f64) of pixel `i` with range `range_mm` (zero range gives zero).
    #[inline]
    pub fn point_f64(&self, i: usize, range_mm: u32) -> [f64; 3] {
        if range_mm == 0 {
            return [0.0; 3];
        }
        let r = f64::from(range_mm);
        let mut p = [0.0; 3];
        for ((pk, dk), ok) in p.iter_mut().zip(&self.dir64).zip(&self.off64) {
            let d = dk.get(i).copied().unwrap_or(0.0);
            let o = ok.get(i).copied().unwrap_or(0.0);
            // The SDK scales the direction by the range unit first, then multiplies by range.
            *pk = r * (d * MM_TO_M) + o;
        }
        p
    }

    /// Sum of xyz (m, f64) over a range image, as a checksum comparable to the SDK's.
    pub fn sum_f64(&self, range_mm: &[u32]) -> [f64; 3] {
        let mut s = [0.0; 3];
        for (i, r) in range_mm.iter().enumerate() {
            let p = self.point_f64(i, *r);
            s[0] += p[0];
            s[1] += p[1];
            s[2] += p[2];
        }
        s
    }
}

/// `out = range·dir + off` over `n` pixels (zero where the range is zero), as one plain indexed
/// loop over slices all cut to the same length, so the compiler drops the bounds checks and
/// vectorises (checked: packed `mulps` on the baseline x86-64 target). The zero-range case is a
/// multiply by a 0/1 mask rather than a branch, which keeps the loop vectorisable.
#[allow(clippy::indexing_slicing)] // Every slice is cut to the common length m first.
fn cartesian_kernel(
    n: usize,
    range_mm: &[u32],
    dir: [&[f32]; 3],
    off: [&[f32]; 3],
    out: [&mut Vec<f32>; 3],
) {
    let [ox, oy, oz] = out;
    let m = [
        n,
        range_mm.len(),
        dir[0].len(),
        dir[1].len(),
        dir[2].len(),
        off[0].len(),
        off[1].len(),
        off[2].len(),
        ox.len(),
        oy.len(),
        oz.len(),
    ]
    .into_iter()
    .min()
    .unwrap_or(0);
    let r = &range_mm[..m];
    let (dx, dy, dz) = (&dir[0][..m], &dir[1][..m], &dir[2][..m]);
    let (fx, fy, fz) = (&off[0][..m], &off[1][..m], &off[2][..m]);
    let (ox, oy, oz) = (&mut ox[..m], &mut oy[..m], &mut oz[..m]);
    let scale = MM_TO_M as f32;
    for i in 0..m {
        // Ranges are below 2^20 mm, so the i32 conversion is exact (and vectorises).
        let rm = (r[i] as i32) as f32 * scale;
        let keep = if r[i] != 0 { 1.0f32 } else { 0.0 };
        ox[i] = (rm * dx[i] + fx[i]) * keep;
        oy[i] = (rm * dy[i] + fy[i]) * keep;
        oz[i] = (rm * dz[i] + fz[i]) * keep;
    }
}
