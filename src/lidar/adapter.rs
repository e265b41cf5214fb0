//! From the Ouster driver's scans to the extractor's [`ScanView`].
//!
//! The driver keeps images **staggered** (pixel `row · W + m`, `m` = measurement id, the column in
//! which the pixel was fired); the extractor reads **destaggered** grids (a column is one azimuth).
//! Measurement column `m` of row `r` lands in destaggered column `c = (m + shift[r]) mod W`
//! (`pixel_shift_by_row`, the SDK's `destagger`). The xyz table is defined per staggered pixel, so
//! its direction and origin are moved with the same shift: the destaggered direction at `(r, c)` is
//! the one of the pixel whose range lands there, and `xyz = range · dir + origin` holds per pixel of
//! the view, bit for bit the driver's [`XyzLut::cartesian_f32`] destaggered.
//!
//! Times: [`ScanView::column_time_ns`] is indexed by measurement id, as the driver gives them. A
//! destaggered pixel `(r, c)` was measured at the time of its staggered column
//! `(c − shift[r]) mod W` ([`Adapter::pixel_time_ns`]); the extractor dates a board by its columns,
//! which is within `max(shift)` columns (≈ 1 ms at 1024 × 10) of that. Columns that did not arrive
//! have no timestamp in the driver's scan; here they get one interpolated between the nearest valid
//! columns (extrapolated at the nominal column period at the ends), so no pixel is dated 0.
//!
//! The adapter owns every buffer and refills it: after the first scan of a shape it allocates
//! nothing.

use super::scan::{Scan, ScanView};
use ouster::meta::SensorInfo;
use ouster::scan::LidarScan;
use ouster::xyz::XyzLut;

/// Millimetres to metres, in f32 as the driver's xyz kernel computes it (so the xyz agree exactly).
const MM_TO_M_F32: f32 = 0.001;

/// Why a driver scan could not be adapted.
#[derive(Debug, thiserror::Error)]
pub enum AdapterError {
    /// The xyz table is not the shape the metadata gives.
    #[error("xyz table is {lut_h}×{lut_w}, the metadata {h}×{w}")]
    LutShape {
        /// Rows of the table.
        lut_h: usize,
        /// Columns of the table.
        lut_w: usize,
        /// Rows from the metadata.
        h: usize,
        /// Columns from the metadata.
        w: usize,
    },
    /// A scan of another shape than the metadata's.
    #[error("scan {frame_id} is {scan_h}×{scan_w}, the metadata {h}×{w}")]
    ScanShape {
        /// Frame id of the scan.
        frame_id: u32,
        /// Its rows.
        scan_h: usize,
        /// Its columns.
        scan_w: usize,
        /// Rows from the metadata.
        h: usize,
        /// Columns from the metadata.
        w: usize,
    },
    /// A channel of the scan has the wrong length.
    #[error("scan {frame_id}: channel `{field}` has {len} entries, expected {expected}")]
    Channel {
        /// Frame id of the scan.
        frame_id: u32,
        /// The channel.
        field: &'static str,
        /// Its length.
        len: usize,
        /// What the shape implies.
        expected: usize,
    },
    /// The metadata's beams are too few or too many for a scan view.
    #[error("metadata gives a {h}×{w} scan; a scan view needs at least 2×2")]
    TooSmall {
        /// Rows.
        h: usize,
        /// Columns.
        w: usize,
    },
}

/// Turns driver scans into extractor scans, reusing its buffers.
#[derive(Debug, Clone)]
pub struct Adapter {
    /// The current scan (beam directions and origins filled once, the rest per scan).
    scan: Scan,
    /// Destaggering shift per row, reduced to `0..W`.
    shift: Vec<usize>,
    /// Nominal time between measurement columns, ns (for columns that did not arrive).
    column_period_ns: f64,
}

impl Adapter {
    /// An adapter for the sensor `info` with its xyz table `lut` (`XyzLut::new(info)`).
    pub fn new(info: &SensorInfo, lut: &XyzLut) -> Result<Self, AdapterError> {
        let w = info.columns_per_frame as usize;
        let h = info.pixels_per_column as usize;
        if lut.width != w || lut.height != h {
            return Err(AdapterError::LutShape {
                lut_h: lut.height,
                lut_w: lut.width,
                h,
                w,
            });
        }
        if w < 2 || h < 2 {
            return Err(AdapterError::TooSmall { h, w });
        }
        let shift: Vec<usize> = (0..h)
            .map(|r| {
                let s = i64::from(info.pixel_shift_by_row.get(r).copied().unwrap_or(0));
                s.rem_euclid(w as i64) as usize
            })
            .collect();
        let n = w * h;
        let mut beam_dir = vec![[0f32; 3]; n];
        let mut beam_origin_m = vec![[0f32; 3]; n];
        let [dx, dy, dz] = lut.directions_f32();
        let [ox, oy, oz] = lut.offsets_f32();
        for (r, &s) in shift.iter().enumerate() {
            for m in 0..w {
                let src = r * w + m;
                let dst = r * w + (m + s) % w;
                if let (Some(d), Some(o), Some(x), Some(y), Some(z), Some(a), Some(b), Some(c)) = (
                    beam_dir.get_mut(dst),
                    beam_origin_m.get_mut(dst),
                    dx.get(src),
                    dy.get(src),
                    dz.get(src),
                    ox.get(src),
                    oy.get(src),
                    oz.get(src),
                ) {
                    *d = [*x, *y, *z];
                    *o = [*a, *b, *c];
                }
            }
        }
        let rate = f64::from(info.frequency_hz.max(1)) * w as f64;
        Ok(Adapter {
            scan: Scan {
                height: h,
                width: w,
                range_m: vec![0.0; n],
                xyz_m: vec![[0.0; 3]; n],
                beam_dir,
                beam_origin_m,
                reflectivity: Some(vec![0; n]),
                column_time_ns: vec![0; w],
            },
            shift,
            column_period_ns: 1e9 / rate,
        })
    }

    /// Refills the adapter's scan from the driver's `scan` and returns it as the extractor's view.
    pub fn adapt(&mut self, scan: &LidarScan) -> Result<ScanView<'_>, AdapterError> {
        self.fill(scan)?;
        Ok(self.scan.view())
    }

    /// The scan of the last [`Adapter::adapt`] (owned; clone it to keep it).
    pub fn scan(&self) -> &Scan {
        &self.scan
    }

    /// Destaggering shift of each row, columns in `0..W`: measurement column `m` of row `r` is
    /// destaggered column `(m + shift[r]) mod W`.
    pub fn row_shift(&self) -> &[usize] {
        &self.shift
    }

    /// Measurement id (staggered column) of destaggered pixel (`row`, `col`).
    pub fn measurement_id(&self, row: usize, col: usize) -> Option<usize> {
        let w = self.scan.width;
        let s = *self.shift.get(row)?;
        (col < w).then(|| (col + w - s) % w)
    }

    /// True measurement time of destaggered pixel (`row`, `col`) of the last scan, ns: the time of
    /// its staggered column.
    pub fn pixel_time_ns(&self, row: usize, col: usize) -> Option<u64> {
        let m = self.measurement_id(row, col)?;
        self.scan.column_time_ns.get(m).copied()
    }

    fn fill(&mut self, src: &LidarScan) -> Result<(), AdapterError> {
        let (w, h) = (self.scan.width, self.scan.height);
        if src.width != w || src.height != h {
            return Err(AdapterError::ScanShape {
                frame_id: src.frame_id,
                scan_h: src.height,
                scan_w: src.width,
                h,
                w,
            });
        }
        let n = w * h;
        let check = |field: &'static str, len: usize, expected: usize| {
            if len == expected {
                Ok(())
            } else {
                Err(AdapterError::Channel {
                    frame_id: src.frame_id,
                    field,
                    len,
                    expected,
                })
            }
        };
        check("range", src.range.len(), n)?;
        check("reflectivity", src.reflectivity.len(), n)?;
        check("timestamps_ns", src.timestamps_ns.len(), w)?;
        check("status", src.status.len(), w)?;
        let refl = self.scan.reflectivity.get_or_insert_with(Vec::new);
        if refl.len() != n {
            refl.clear();
            refl.resize(n, 0);
        }
        destagger_rows(
            w,
            &self.shift,
            &src.range,
            &src.reflectivity,
            &self.scan.beam_dir,
            &self.scan.beam_origin_m,
            &mut self.scan.range_m,
            &mut self.scan.xyz_m,
            refl,
        );
        fill_column_times(
            &src.timestamps_ns,
            &src.status,
            self.column_period_ns,
            &mut self.scan.column_time_ns,
        );
        Ok(())
    }
}

/// Destaggers range (mm → m) and reflectivity row by row and computes xyz from the destaggered
/// beam table. Each row is two contiguous runs (the cyclic shift), so the inner loops are plain
/// slice loops.
#[allow(clippy::too_many_arguments)] // The planes of one scan, kept apart so the loop vectorises.
fn destagger_rows(
    w: usize,
    shift: &[usize],
    range_mm: &[u32],
    refl_in: &[u8],
    dir: &[[f32; 3]],
    origin: &[[f32; 3]],
    range_m: &mut [f32],
    xyz_m: &mut [[f32; 3]],
    refl_out: &mut [u16],
) {
    let rows = range_mm
        .chunks_exact(w)
        .zip(refl_in.chunks_exact(w))
        .zip(dir.chunks_exact(w).zip(origin.chunks_exact(w)))
        .zip(range_m.chunks_exact_mut(w))
        .zip(xyz_m.chunks_exact_mut(w).zip(refl_out.chunks_exact_mut(w)))
        .zip(shift);
    for (((((r_in, f_in), (d, o)), r_out), (x_out, f_out)), &s) in rows {
        // Measurement columns [0, w − s) land at [s, w), [w − s, w) at [0, s).
        let s = s.min(w);
        let (r_head, r_tail) = r_in.split_at(w - s);
        let (f_head, f_tail) = f_in.split_at(w - s);
        let (d_tail, d_head) = d.split_at(s);
        let (o_tail, o_head) = o.split_at(s);
        let (ro_tail, ro_head) = r_out.split_at_mut(s);
        let (xo_tail, xo_head) = x_out.split_at_mut(s);
        let (fo_tail, fo_head) = f_out.split_at_mut(s);
        run(r_head, f_head, d_head, o_head, ro_head, xo_head, fo_head);
        run(r_tail, f_tail, d_tail, o_tail, ro_tail, xo_tail, fo_tail);
    }
}

/// One contiguous run: the xyz formula of [`XyzLut::cartesian_f32`] (same operations in the same
/// order, so the results are identical), zero where the range is zero.
#[inline(always)]
fn run(
    r_in: &[u32],
    f_in: &[u8],
    d: &[[f32; 3]],
    o: &[[f32; 3]],
    r_out: &mut [f32],
    x_out: &mut [[f32; 3]],
    f_out: &mut [u16],
) {
    for ((((((&r, &f), d), o), ro), xo), fo) in r_in
        .iter()
        .zip(f_in)
        .zip(d)
        .zip(o)
        .zip(r_out.iter_mut())
        .zip(x_out.iter_mut())
        .zip(f_out.iter_mut())
    {
        // Ranges are below 2^20 mm, so the i32 conversion is exact.
        let rm = (r as i32) as f32 * MM_TO_M_F32;
        let keep = if r != 0 { 1.0f32 } else { 0.0 };
        *ro = rm;
        *xo = [
            (rm * d[0] + o[0]) * keep,
            (rm * d[1] + o[1]) * keep,
            (rm * d[2] + o[2]) * keep,
        ];
        *fo = u16::from(f);
    }
}

/// Column times: the sensor's where the column arrived valid; elsewhere interpolated between the
/// nearest valid columns, or extrapolated from the nearest one at `period_ns` per column.
fn fill_column_times(ts: &[u64], status: &[u32], period_ns: f64, out: &mut Vec<u64>) {
    out.clear();
    out.extend_from_slice(ts);
    let valid = |m: usize| status.get(m).is_some_and(|s| s & 1 != 0);
    let mut prev: Option<usize> = None;
    let mut m = 0;
    let w = ts.len();
    while m < w {
        if valid(m) {
            prev = Some(m);
            m += 1;
            continue;
        }
        // A run of missing columns [m, end).
        let end = (m..w).find(|&k| valid(k)).unwrap_or(w);
        let next = (end < w).then_some(end);
        let at = |k: usize| ts.get(k).copied().unwrap_or(0) as f64;
        for k in m..end {
            let t = match (prev, next) {
                (Some(a), Some(b)) => at(a) + (at(b) - at(a)) * (k - a) as f64 / (b - a) as f64,
                (Some(a), None) => at(a) + (k - a) as f64 * period_ns,
                (None, Some(b)) => at(b) - (b - k) as f64 * period_ns,
                (None, None) => 0.0,
            };
            if let Some(o) = out.get_mut(k) {
                *o = t.max(0.0).round() as u64;
            }
        }
        m = end;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_column_times_are_interpolated_and_extrapolated() {
        let ts = [0, 1000, 0, 0, 1300, 0];
        let st = [0, 1, 0, 0, 1, 0];
        let mut out = Vec::new();
        fill_column_times(&ts, &st, 100.0, &mut out);
        assert_eq!(out, vec![900, 1000, 1100, 1200, 1300, 1400]);
        fill_column_times(&[0; 3], &[0; 3], 100.0, &mut out);
        assert_eq!(out, vec![0, 0, 0]);
    }
}
