//! Analytic ray casting against the few shapes a calibration scene needs: planes, oriented boxes,
//! capsules (spheres are capsules of zero length) and the board rectangle.

use nalgebra::{Isometry3, Point3, Vector3};

/// Rays closer than this to their origin are ignored (self-intersection guard), metres.
const MIN_HIT_M: f64 = 1e-4;

/// An infinite plane `n · p = d`.
#[derive(Debug, Clone, Copy)]
pub struct PlaneShape {
    /// Unit normal.
    pub normal: Vector3<f64>,
    /// Offset, metres.
    pub d: f64,
}

/// A box with half sizes `half_m` along the axes of `world_from_box`.
#[derive(Debug, Clone, Copy)]
pub struct BoxShape {
    /// Pose of the box centre.
    pub world_from_box: Isometry3<f64>,
    /// Half extents, metres.
    pub half_m: Vector3<f64>,
}

/// All points within `radius_m` of the segment `a`–`b`.
#[derive(Debug, Clone, Copy)]
pub struct Capsule {
    /// Segment start.
    pub a: Point3<f64>,
    /// Segment end.
    pub b: Point3<f64>,
    /// Radius, metres.
    pub radius_m: f64,
}

/// Distance along the ray `o + t·u` (unit `u`) to the plane, if ahead.
pub fn hit_plane(p: &PlaneShape, o: &Vector3<f64>, u: &Vector3<f64>) -> Option<f64> {
    let s = p.normal.dot(u);
    if s.abs() < 1e-12 {
        return None;
    }
    let t = (p.d - p.normal.dot(o)) / s;
    (t > MIN_HIT_M).then_some(t)
}

/// Slab test in the box frame.
// Indices: k < 3 into fixed-size 3-vectors.
#[allow(clippy::indexing_slicing)]
pub fn hit_box(b: &BoxShape, o: &Vector3<f64>, u: &Vector3<f64>) -> Option<f64> {
    let inv = b.world_from_box.inverse();
    let ol = inv * Point3::from(*o);
    let ul = inv * u;
    let mut t0 = f64::NEG_INFINITY;
    let mut t1 = f64::INFINITY;
    for k in 0..3 {
        let h = b.half_m[k];
        if ul[k].abs() < 1e-15 {
            if ol[k].abs() > h {
                return None;
            }
            continue;
        }
        let ta = (-h - ol[k]) / ul[k];
        let tb = (h - ol[k]) / ul[k];
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    if t0 > t1 {
        return None;
    }
    if t0 > MIN_HIT_M {
        Some(t0)
    } else if t1 > MIN_HIT_M {
        Some(t1)
    } else {
        None
    }
}

/// Ray–capsule intersection (the cylinder body, then the two end spheres).
pub fn hit_capsule(c: &Capsule, o: &Vector3<f64>, u: &Vector3<f64>) -> Option<f64> {
    let a = c.a.coords;
    let ba = c.b.coords - a;
    let oa = o - a;
    let baba = ba.dot(&ba);
    let r = c.radius_m;
    let mut best: Option<f64> = None;
    let mut take = |t: f64| {
        if t > MIN_HIT_M && best.is_none_or(|b| t < b) {
            best = Some(t);
        }
    };
    if baba > 1e-12 {
        // Cylinder: |(oa + t u) − ((oa + t u)·ba/|ba|²) ba|² = r².
        let bard = ba.dot(u);
        let baoa = ba.dot(&oa);
        let k2 = baba - bard * bard;
        let k1 = baba * oa.dot(u) - baoa * bard;
        let k0 = baba * oa.dot(&oa) - baoa * baoa - r * r * baba;
        if k2.abs() > 1e-15 {
            let disc = k1 * k1 - k2 * k0;
            if disc >= 0.0 {
                let sq = disc.sqrt();
                for t in [(-k1 - sq) / k2, (-k1 + sq) / k2] {
                    let y = baoa + t * bard;
                    if y > 0.0 && y < baba {
                        take(t);
                    }
                }
            }
        }
    }
    for centre in [a, c.b.coords] {
        let oc = o - centre;
        let b = oc.dot(u);
        let cc = oc.dot(&oc) - r * r;
        let disc = b * b - cc;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            take(-b - sq);
            take(-b + sq);
        }
    }
    best
}

/// Ray against the board rectangle `[x0, y0, x1, y1]` in the board plane z = 0; returns the
/// distance and the hit point in the board frame.
pub fn hit_rect(
    board_in_world: &Isometry3<f64>,
    outline: &[f64; 4],
    o: &Vector3<f64>,
    u: &Vector3<f64>,
) -> Option<(f64, f64, f64)> {
    let inv = board_in_world.inverse();
    let ol = inv * Point3::from(*o);
    let ul = inv * u;
    if ul.z.abs() < 1e-12 {
        return None;
    }
    let t = -ol.z / ul.z;
    if t <= MIN_HIT_M {
        return None;
    }
    let x = ol.x + t * ul.x;
    let y = ol.y + t * ul.y;
    let [x0, y0, x1, y1] = *outline;
    (x >= x0 && x <= x1 && y >= y0 && y <= y1).then_some((t, x, y))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_hit_where_expected() {
        let o = Vector3::zeros();
        let u = Vector3::x();
        let p = PlaneShape {
            normal: Vector3::x(),
            d: 5.0,
        };
        assert!((hit_plane(&p, &o, &u).unwrap() - 5.0).abs() < 1e-12);
        let b = BoxShape {
            world_from_box: Isometry3::translation(3.0, 0.0, 0.0),
            half_m: Vector3::new(0.5, 0.5, 0.5),
        };
        assert!((hit_box(&b, &o, &u).unwrap() - 2.5).abs() < 1e-12);
        assert!(hit_box(&b, &o, &Vector3::y()).is_none());
        let c = Capsule {
            a: Point3::new(2.0, 0.0, -1.0),
            b: Point3::new(2.0, 0.0, 1.0),
            radius_m: 0.2,
        };
        assert!((hit_capsule(&c, &o, &u).unwrap() - 1.8).abs() < 1e-9);
        // Rays over the top: every hit is on the surface (radius from the segment) and the first.
        for z in [0.9, 1.1, 1.15, 1.19] {
            let dir = Vector3::new(2.0, 0.0, z).normalize();
            let t = hit_capsule(&c, &o, &dir).unwrap();
            let hit = dir * t;
            let along = (hit.z).clamp(-1.0, 1.0);
            let dist = (hit - Vector3::new(2.0, 0.0, along)).norm();
            assert!((dist - 0.2).abs() < 1e-9, "z {z}: {dist}");
            // Just before the hit the ray is outside.
            let before = dir * (t - 1e-6);
            let along = before.z.clamp(-1.0, 1.0);
            assert!((before - Vector3::new(2.0, 0.0, along)).norm() > 0.2);
        }
        assert!(hit_capsule(&c, &o, &Vector3::new(2.0, 0.0, 1.3).normalize()).is_none());
        let board = Isometry3::translation(2.0, 0.0, 0.0)
            * Isometry3::rotation(Vector3::new(0.0, std::f64::consts::FRAC_PI_2, 0.0));
        let (t, _, _) = hit_rect(&board, &[-0.1, -0.1, 0.1, 0.1], &o, &u).unwrap();
        assert!((t - 2.0).abs() < 1e-12);
        assert!(hit_rect(&board, &[0.05, 0.05, 0.1, 0.1], &o, &u).is_none());
    }
}
