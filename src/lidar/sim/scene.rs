//! A calibration scene: a room (ground and walls), boxes, a person holding the board, and the board
//! itself, with the board's motion over a scan.

use super::raycast::{BoxShape, Capsule, PlaneShape, hit_box, hit_capsule, hit_plane, hit_rect};
use crate::board::Board;
use crate::lidar::plane::SplitMix64;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// What a ray hit; the simulator's per-pixel truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Surface {
    /// No return (nothing hit, out of range, or a dropout).
    Nothing = 0,
    /// The board.
    Board = 1,
    /// The person holding it (body, arms, hands).
    Person = 2,
    /// The ground.
    Ground = 3,
    /// A wall.
    Wall = 4,
    /// A box (clutter).
    Clutter = 5,
}

/// How the board moves during a scan.
#[derive(Debug, Clone, Copy)]
pub enum BoardMotion {
    /// Held still with a hand tremor of this amplitude (metres; ~1 mm for a person holding still).
    Hold {
        /// Tremor amplitude, metres.
        tremor_m: f64,
    },
    /// Moved at constant velocity about its centre.
    Moving {
        /// Linear velocity, sensor frame, m/s.
        velocity_m_s: Vector3<f64>,
        /// Angular velocity, sensor frame, rad/s.
        omega_rad_s: Vector3<f64>,
    },
}

/// The person holding the board, as capsules (torso, head, legs, arms, hands).
#[derive(Debug, Clone)]
pub struct Person {
    /// Torso, head and legs: fixed over the scan.
    pub body: Vec<Capsule>,
    /// Shoulders (arm roots), fixed.
    pub shoulders: [Point3<f64>; 2],
    /// Where each hand grips the board, in the board frame (on the outline's left and right edges).
    pub grips_in_board: [Point3<f64>; 2],
}

/// Hand capsule radius, metres.
const HAND_RADIUS_M: f64 = 0.03;
/// Arm capsule radius, metres.
const ARM_RADIUS_M: f64 = 0.045;

/// A ray's hit: distance, surface, and for the board the hit point in the board frame.
pub type Hit = (f64, Surface, Option<(f64, f64)>);

/// A whole scene.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Ground and walls.
    pub planes: Vec<(PlaneShape, Surface)>,
    /// Boxes on the ground.
    pub boxes: Vec<BoxShape>,
    /// The person, if any.
    pub person: Option<Person>,
    /// The board's pose at the scan's reference time (its first column), if a board is in the scene.
    pub board_in_sensor: Option<Isometry3<f64>>,
    /// The board's outline, board frame.
    pub outline: [f64; 4],
    /// How the board moves.
    pub motion: BoardMotion,
    /// Tremor phases (per axis), radians.
    tremor_phase: [f64; 3],
}

/// Tremor frequency, Hz (physiological tremor is 8–12 Hz).
pub const TREMOR_HZ: f64 = 9.0;

/// What a scene should contain.
#[derive(Debug, Clone)]
pub struct SceneSpec {
    /// Put a board in the scene.
    pub board: bool,
    /// Put a person in the scene (holding the board when there is one, else standing alone).
    pub person: bool,
    /// Number of boxes.
    pub boxes: usize,
    /// Walls around the sensor (a room); without them an open field, nothing behind the person
    /// but the ground (drawn either way, so the rest of the scene is the same).
    pub walls: bool,
    /// Range to the board centre, metres: drawn uniformly in this interval.
    pub board_range_m: (f64, f64),
    /// Largest tilt of the board away from facing the sensor, radians (each of yaw and pitch).
    pub max_tilt_rad: f64,
    /// Azimuth interval (sensor frame, radians) in which the board is placed.
    pub board_azimuth_rad: (f64, f64),
    /// Sensor height above the ground, metres: drawn in this interval.
    pub sensor_height_m: (f64, f64),
    /// How the board moves.
    pub motion: BoardMotion,
}

impl Default for SceneSpec {
    fn default() -> Self {
        SceneSpec {
            board: true,
            person: true,
            boxes: 4,
            walls: true,
            board_range_m: (1.0, 4.0),
            max_tilt_rad: 45f64.to_radians(),
            board_azimuth_rad: (-0.5, 0.5),
            sensor_height_m: (1.0, 1.8),
            motion: BoardMotion::Hold { tremor_m: 0.001 },
        }
    }
}

fn uniform(rng: &mut SplitMix64, (lo, hi): (f64, f64)) -> f64 {
    lo + (hi - lo) * rng.uniform()
}

impl Scene {
    /// Draws a random scene to `spec` for `board`.
    pub fn random(spec: &SceneSpec, board: &Board, rng: &mut SplitMix64) -> Scene {
        let outline = board.outline();
        let h = uniform(rng, spec.sensor_height_m);
        let ground_z = -h;
        let up = Vector3::z();
        let mut planes = vec![(
            PlaneShape {
                normal: up,
                d: ground_z,
            },
            Surface::Ground,
        )];
        // A room around the sensor: four walls 6–14 m away.
        for (n, s) in [
            (Vector3::x(), 1.0),
            (-Vector3::x(), 1.0),
            (Vector3::y(), 1.0),
            (-Vector3::y(), 1.0),
        ] {
            let dist = uniform(rng, (6.0, 14.0)) * s;
            if spec.walls {
                planes.push((PlaneShape { normal: n, d: dist }, Surface::Wall));
            }
        }

        let azimuth = uniform(rng, spec.board_azimuth_rad);
        let range = uniform(rng, spec.board_range_m);
        let centre_height = uniform(rng, (0.9, 1.5));
        let toward = Vector3::new(azimuth.cos(), azimuth.sin(), 0.0);
        let centre = Point3::from(toward * range + up * (ground_z + centre_height));

        let board_in_sensor = spec.board.then(|| {
            // Facing the sensor: board z (into the board) along the line of sight, x to the right
            // as seen from the sensor, then yaw, pitch and a small roll.
            let z = centre.coords.normalize();
            let x = z.cross(&up).normalize();
            let y = z.cross(&x);
            let facing = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
            let yaw = uniform(rng, (-spec.max_tilt_rad, spec.max_tilt_rad));
            let pitch = uniform(rng, (-spec.max_tilt_rad, spec.max_tilt_rad));
            let roll = uniform(rng, (-0.3, 0.3));
            let tilt = Rotation3::from_euler_angles(pitch, yaw, roll);
            let rot = UnitQuaternion::from_rotation_matrix(&(facing * tilt));
            let c_board = Vector3::new(
                0.5 * (outline[0] + outline[2]),
                0.5 * (outline[1] + outline[3]),
                0.0,
            );
            let t = centre.coords - rot * c_board;
            Isometry3::from_parts(Translation3::from(t), rot)
        });

        let person = spec.person.then(|| {
            // Standing 0.3–0.6 m behind the board's centre (or where it would be), facing the
            // sensor, the torso's front at least 10 cm behind the board's farthest corner.
            let torso_radius = uniform(rng, (0.14, 0.18));
            let depth = board_in_sensor.map_or(0.0, |pose| {
                let [x0, y0, x1, y1] = outline;
                [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
                    .iter()
                    .map(|&(x, y)| (pose * Point3::new(x, y, 0.0) - centre).dot(&toward))
                    .fold(0.0, f64::max)
            });
            let behind = uniform(rng, (0.3, 0.6)).max(depth + 0.1) + torso_radius;
            let feet = Point3::new(
                centre.x + toward.x * behind,
                centre.y + toward.y * behind,
                ground_z,
            );
            let side = toward.cross(&up).normalize();
            let hip = feet + up * 0.9;
            let shoulder_mid = feet + up * 1.45;
            let mut body = vec![
                Capsule {
                    a: hip,
                    b: shoulder_mid - up * 0.05,
                    radius_m: torso_radius,
                },
                Capsule {
                    a: shoulder_mid + up * 0.2,
                    b: shoulder_mid + up * 0.2,
                    radius_m: 0.11,
                },
            ];
            for s in [-1.0, 1.0] {
                body.push(Capsule {
                    a: feet + side * (0.1 * s) + up * 0.07,
                    b: hip + side * (0.1 * s),
                    radius_m: 0.07,
                });
            }
            let ymid = 0.5 * (outline[1] + outline[3]);
            Person {
                body,
                shoulders: [shoulder_mid - side * 0.2, shoulder_mid + side * 0.2],
                grips_in_board: [
                    Point3::new(outline[0], ymid, 0.0),
                    Point3::new(outline[2], ymid, 0.0),
                ],
            }
        });

        let mut boxes = Vec::new();
        let mut tries = 0;
        while boxes.len() < spec.boxes && tries < 100 {
            tries += 1;
            let az = uniform(rng, (-std::f64::consts::PI, std::f64::consts::PI));
            let dist = uniform(rng, (2.0, 6.0));
            let half = Vector3::new(
                uniform(rng, (0.3, 0.75)),
                uniform(rng, (0.3, 0.75)),
                uniform(rng, (0.3, 0.75)),
            );
            // Keep the board's line of sight and the person clear.
            let daz = (az - azimuth + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            if daz.abs() < 0.45 && dist < range + 2.5 {
                continue;
            }
            let c = Vector3::new(dist * az.cos(), dist * az.sin(), ground_z + half.z);
            let yaw = uniform(rng, (0.0, std::f64::consts::PI));
            boxes.push(BoxShape {
                world_from_box: Isometry3::new(c, Vector3::new(0.0, 0.0, yaw)),
                half_m: half,
            });
        }

        Scene {
            planes,
            boxes,
            person,
            board_in_sensor,
            outline,
            motion: spec.motion,
            tremor_phase: [
                uniform(rng, (0.0, 6.3)),
                uniform(rng, (0.0, 6.3)),
                uniform(rng, (0.0, 6.3)),
            ],
        }
    }

    /// Sets the tremor's phases (per axis, radians, at the scan's reference time), so that a scene
    /// drawn for one scan of a longer hold continues the hold's tremor instead of restarting its
    /// own at every scan.
    pub fn set_tremor_phase(&mut self, phase: [f64; 3]) {
        self.tremor_phase = phase;
    }

    /// The board's pose `dt_s` seconds after the scan's reference time.
    pub fn board_at(&self, dt_s: f64) -> Option<Isometry3<f64>> {
        let pose = self.board_in_sensor?;
        let [x0, y0, x1, y1] = self.outline;
        let centre = pose * Point3::new(0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0);
        Some(match self.motion {
            BoardMotion::Hold { tremor_m } => {
                let w = std::f64::consts::TAU * TREMOR_HZ * dt_s;
                let [a, b, c] = self.tremor_phase;
                let shift = Vector3::new((w + a).sin(), (w + b).sin(), (w + c).sin()) * tremor_m;
                Isometry3::from_parts(Translation3::from(shift), UnitQuaternion::identity()) * pose
            }
            BoardMotion::Moving {
                velocity_m_s,
                omega_rad_s,
            } => {
                // Rotate about the board centre, then translate.
                let rot = UnitQuaternion::from_scaled_axis(omega_rad_s * dt_s);
                let about = Isometry3::from_parts(
                    Translation3::from(centre.coords - rot * centre.coords + velocity_m_s * dt_s),
                    rot,
                );
                about * pose
            }
        })
    }

    /// Casts one ray at time offset `dt_s`: distance, surface, and for the board the hit point in
    /// the board frame.
    pub fn cast(
        &self,
        o: &Vector3<f64>,
        u: &Vector3<f64>,
        board_now: Option<&Isometry3<f64>>,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut take = |t: f64, s: Surface, uv: Option<(f64, f64)>| {
            if best.is_none_or(|(b, _, _)| t < b) {
                best = Some((t, s, uv));
            }
        };
        for (p, s) in &self.planes {
            if let Some(t) = hit_plane(p, o, u) {
                take(t, *s, None);
            }
        }
        for b in &self.boxes {
            if let Some(t) = hit_box(b, o, u) {
                take(t, Surface::Clutter, None);
            }
        }
        if let Some(person) = &self.person {
            for c in &person.body {
                if let Some(t) = hit_capsule(c, o, u) {
                    take(t, Surface::Person, None);
                }
            }
            if let Some(pose) = board_now {
                for c in arm_and_hand_capsules(person, pose, &self.outline) {
                    if let Some(t) = hit_capsule(&c, o, u) {
                        take(t, Surface::Person, None);
                    }
                }
            }
        }
        if let Some(pose) = board_now
            && let Some((t, x, y)) = hit_rect(pose, &self.outline, o, u)
        {
            take(t, Surface::Board, Some((x, y)));
        }
        best
    }
}

/// The arms (shoulder to the grip, behind the board's edge) and the hands (wrapped over the edge,
/// in front of the printed face, so they occlude the board's rim as real hands do).
// Indices: k < 2 into two-element arrays, 2k + 1 < 4.
#[allow(clippy::indexing_slicing)]
fn arm_and_hand_capsules(
    person: &Person,
    board_in_sensor: &Isometry3<f64>,
    outline: &[f64; 4],
) -> [Capsule; 4] {
    let width = outline[2] - outline[0];
    let inward = [1.0, -1.0];
    let mut out = [Capsule {
        a: Point3::origin(),
        b: Point3::origin(),
        radius_m: 0.0,
    }; 4];
    for k in 0..2 {
        let g = person.grips_in_board[k];
        let s = inward[k];
        // Board z points away from the sensor: the hand is at negative z (in front of the face).
        let hand_a = board_in_sensor * Point3::new(g.x + s * 0.04, g.y, -(HAND_RADIUS_M + 0.004));
        let hand_b = board_in_sensor
            * Point3::new(g.x - s * 0.02, g.y + 0.02 * width.signum(), -HAND_RADIUS_M);
        let wrist = board_in_sensor * Point3::new(g.x - s * 0.05, g.y, ARM_RADIUS_M + 0.01);
        out[2 * k] = Capsule {
            a: hand_a,
            b: hand_b,
            radius_m: HAND_RADIUS_M,
        };
        out[2 * k + 1] = Capsule {
            a: wrist,
            b: person.shoulders[k],
            radius_m: ARM_RADIUS_M,
        };
    }
    out
}
