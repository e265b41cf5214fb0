//! Synthetic sensor data with exact truth: camera images of the board (`render`). Pure: no I/O, no
//! clock; every random choice comes from an explicit seed.

pub mod recording;
pub mod render;

/// SplitMix64: a small, fast, well-distributed generator, enough for noise and scene layout.
/// Deterministic per seed so that every synthetic test case can be reproduced from its seed.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// An ideal pinhole camera (no distortion): the simplest lens for synthetic scenes and tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IdealPinhole {
    /// Focal lengths, pixels.
    pub fx: f64,
    pub fy: f64,
    /// Principal point, pixels.
    pub cx: f64,
    pub cy: f64,
    /// Image size, pixels.
    pub width: u32,
    pub height: u32,
}

impl crate::camera::Projection for IdealPinhole {
    fn project(&self, p: &nalgebra::Vector3<f64>) -> Option<nalgebra::Vector2<f64>> {
        if p.z <= 0.0 {
            return None;
        }
        Some(nalgebra::Vector2::new(
            self.fx * p.x / p.z + self.cx,
            self.fy * p.y / p.z + self.cy,
        ))
    }

    fn project_with_jacobian(
        &self,
        p: &nalgebra::Vector3<f64>,
    ) -> Option<(nalgebra::Vector2<f64>, nalgebra::Matrix2x3<f64>)> {
        let px = self.project(p)?;
        let iz = 1.0 / p.z;
        let j = nalgebra::Matrix2x3::new(
            self.fx * iz,
            0.0,
            -self.fx * p.x * iz * iz,
            0.0,
            self.fy * iz,
            -self.fy * p.y * iz * iz,
        );
        Some((px, j))
    }

    fn unproject(
        &self,
        px: &nalgebra::Vector2<f64>,
    ) -> Result<nalgebra::Vector3<f64>, crate::camera::LensError> {
        Ok(
            nalgebra::Vector3::new((px.x - self.cx) / self.fx, (px.y - self.cy) / self.fy, 1.0)
                .normalize(),
        )
    }

    fn image_size(&self) -> [u32; 2] {
        [self.width, self.height]
    }
}
