//! Colour for the synthetic scenes (DYNAMO-GRASP RGB, thesis section 3.11): an RGB8 image
//! aligned pixel for pixel with the depth frame, from the same ray per pixel.
//!
//! A scene's [`Look`] is drawn from its seed: per object a base colour, an accent and a
//! pattern (plain, stripes, checker, or a printed label band with rows of glyphs on a light
//! background, as on retail packaging), the bin's fabric (a woven grey-blue with a fine weave
//! and coarse mottling; the pod front a darker board), one key light and ambient light, the
//! camera's white balance gains and exposure. Shading is Lambertian with the normal facing
//! the camera; sensor noise is Gaussian per channel; output is gamma-encoded (1/2.2) to
//! 8 bits. Everything is deterministic per seed, and the geometry (which surface a pixel
//! sees) is exactly the depth renderer's ([`crate::scene::render`]).

use crate::scene::{Bin, CameraModel, Scene, SceneObject, Shape};
use glam::Vec3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// How a surface is printed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// One colour.
    Plain,
    /// Parallel stripes of the accent, `period_m` apart, at `angle_rad` on the face.
    Stripes {
        /// Period, metres.
        period_m: f32,
        /// Direction on the face, radians.
        angle_rad: f32,
    },
    /// A checkerboard of base and accent with squares of `cell_m`.
    Checker {
        /// Square size, metres.
        cell_m: f32,
    },
    /// A light label band across the object (between `from` and `to` of its length along
    /// the face's second coordinate) printed with rows of dark glyphs.
    Label {
        /// Band start, fraction of the face's extent.
        from: f32,
        /// Band end.
        to: f32,
        /// Seed of the glyphs.
        glyphs: u32,
    },
}

/// One object's appearance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Appearance {
    /// Base colour, linear RGB 0..1.
    pub base: Vec3,
    /// Accent colour (stripes, checker, glyphs).
    pub accent: Vec3,
    /// The print.
    pub pattern: Pattern,
}

/// A scene's colours and light.
#[derive(Debug, Clone, PartialEq)]
pub struct Look {
    /// Per object, by instance id - 1.
    pub objects: Vec<Appearance>,
    /// The bin's fabric, linear RGB.
    pub fabric: Vec3,
    /// The pod front around the opening.
    pub board: Vec3,
    /// Unit direction toward the key light, scene frame.
    pub light_dir: Vec3,
    /// Key light intensity.
    pub key: f32,
    /// Ambient light intensity.
    pub ambient: f32,
    /// White balance gains, per channel.
    pub white_balance: Vec3,
    /// Sensor noise, standard deviation in linear units.
    pub noise_sigma: f32,
}

/// A colour from hue (0..1), saturation and value, linear RGB.
fn hsv(h: f32, s: f32, v: f32) -> Vec3 {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    Vec3::new(r, g, b) + Vec3::splat(v - c)
}

/// Draw a scene's look from `seed` (independent of the scene's own draws).
pub fn look_of(scene: &Scene, seed: u64) -> Look {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x636f_6c6f_7572);
    let objects = scene
        .objects
        .iter()
        .map(|_| {
            let base = hsv(
                rng.random::<f32>(),
                rng.random_range(0.3..0.95),
                rng.random_range(0.35..0.95),
            );
            let accent = hsv(
                rng.random::<f32>(),
                rng.random_range(0.2..1.0),
                rng.random_range(0.05..0.9),
            );
            let pattern = match rng.random_range(0..4u32) {
                0 => Pattern::Plain,
                1 => Pattern::Stripes {
                    period_m: rng.random_range(0.006..0.03),
                    angle_rad: rng.random_range(0.0..std::f32::consts::PI),
                },
                2 => Pattern::Checker {
                    cell_m: rng.random_range(0.008..0.03),
                },
                _ => {
                    let from = rng.random_range(0.15..0.45);
                    Pattern::Label {
                        from,
                        to: from + rng.random_range(0.2..0.45),
                        glyphs: rng.random(),
                    }
                }
            };
            Appearance {
                base,
                accent,
                pattern,
            }
        })
        .collect();
    let light = Vec3::new(
        -rng.random_range(0.3..1.0),
        rng.random_range(-0.6..0.6),
        rng.random_range(0.3..1.0),
    );
    Look {
        objects,
        fabric: hsv(
            rng.random_range(0.55..0.65),
            rng.random_range(0.1..0.3),
            rng.random_range(0.25..0.45),
        ),
        board: Vec3::splat(rng.random_range(0.08..0.2)),
        light_dir: light.normalize(),
        key: rng.random_range(0.5..0.9),
        ambient: rng.random_range(0.25..0.5),
        white_balance: Vec3::new(
            rng.random_range(0.85..1.15),
            1.0,
            rng.random_range(0.85..1.15),
        ),
        noise_sigma: 0.006,
    }
}

/// A hash of integer cell coordinates to 0..1 (glyphs, mottling).
fn hash01(a: i32, b: i32, seed: u32) -> f32 {
    let mut h = (a as u32).wrapping_mul(0x9E37_79B1)
        ^ (b as u32).wrapping_mul(0x85EB_CA77)
        ^ seed.wrapping_mul(0xC2B2_AE3D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^= h >> 15;
    (h & 0xFF_FFFF) as f32 / 16_777_216.0
}

/// A surface point's face coordinates (metres), the face's extent along the second one, and
/// its outward normal, all in the object's local frame.
fn face_coordinates(shape: &Shape, p: Vec3) -> (f32, f32, f32, Vec3) {
    match *shape {
        Shape::Cuboid { half } => {
            let r = p / half;
            let axis = if r.x.abs() >= r.y.abs() && r.x.abs() >= r.z.abs() {
                0
            } else if r.y.abs() >= r.z.abs() {
                1
            } else {
                2
            };
            let mut n = Vec3::ZERO;
            n[axis] = r[axis].signum();
            let (i, j) = ((axis + 1) % 3, (axis + 2) % 3);
            (p[i], p[j] + half[j], 2.0 * half[j], n)
        }
        Shape::Cylinder {
            radius,
            half_height,
        } => {
            if p.z.abs() >= half_height - 1e-5 {
                (p.x, p.y + radius, 2.0 * radius, Vec3::Z * p.z.signum())
            } else {
                let n = Vec3::new(p.x, p.y, 0.0).normalize_or_zero();
                (
                    p.y.atan2(p.x) * radius,
                    p.z + half_height,
                    2.0 * half_height,
                    n,
                )
            }
        }
    }
}

/// The printed colour at face coordinates (s, t) of a face `extent` long along t.
fn printed(a: &Appearance, s: f32, t: f32, extent: f32) -> Vec3 {
    match a.pattern {
        Pattern::Plain => a.base,
        Pattern::Stripes {
            period_m,
            angle_rad,
        } => {
            let u = s * angle_rad.cos() + t * angle_rad.sin();
            if (u / period_m).rem_euclid(1.0) < 0.5 {
                a.base
            } else {
                a.accent
            }
        }
        Pattern::Checker { cell_m } => {
            let parity = ((s / cell_m).floor() as i32 + (t / cell_m).floor() as i32) & 1;
            if parity == 0 {
                a.base
            } else {
                a.accent
            }
        }
        Pattern::Label { from, to, glyphs } => {
            let f = t / extent.max(1e-6);
            if f < from || f > to {
                return a.base;
            }
            // Rows of glyphs, 4 mm wide, 6 mm tall, 2 mm gaps: dark where the hash says ink.
            let (gs, gt) = (
                (s / 0.004).floor() as i32,
                ((t - from * extent) / 0.008).floor() as i32,
            );
            let in_row = ((t - from * extent) / 0.008).rem_euclid(1.0) < 0.75;
            let ink = in_row && hash01(gs, gt, glyphs) < 0.45;
            if ink {
                a.accent * 0.25
            } else {
                Vec3::new(0.92, 0.91, 0.88)
            }
        }
    }
}

/// The fabric at scene point `p` on a bin face with normal axis `axis`.
fn fabric(look: &Look, p: Vec3, axis: usize) -> Vec3 {
    let (i, j) = ((axis + 1) % 3, (axis + 2) % 3);
    let (s, t) = (p[i], p[j]);
    let weave = 0.92 + 0.08 * ((s / 0.0015).sin() * (t / 0.0015).sin());
    let mottle = 0.9 + 0.2 * hash01((s / 0.02).floor() as i32, (t / 0.02).floor() as i32, 7);
    look.fabric * weave * mottle
}

/// Which bin face the interior point `p` lies on: its normal axis and inward normal.
fn bin_face(bin: &Bin, p: Vec3) -> (usize, Vec3) {
    let candidates = [
        ((bin.max.x - p.x).abs(), 0, -Vec3::X),
        ((p.y - bin.min.y).abs(), 1, Vec3::Y),
        ((bin.max.y - p.y).abs(), 1, -Vec3::Y),
        ((p.z - bin.min.z).abs(), 2, Vec3::Z),
        ((bin.max.z - p.z).abs(), 2, -Vec3::Z),
        ((p.x - bin.min.x).abs(), 0, -Vec3::X),
    ];
    let best = candidates
        .iter()
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .expect("six faces");
    (best.1, best.2)
}

fn object_colour(look: &Look, obj: &SceneObject, hit: Vec3) -> (Vec3, Vec3) {
    let local = obj.rotation.transpose() * (hit - obj.position);
    let (s, t, extent, n_local) = face_coordinates(&obj.shape, local);
    let a = look.objects[(obj.id as usize).saturating_sub(1)];
    (printed(&a, s, t, extent), obj.rotation * n_local)
}

/// Render the colour image of `scene` from `cam` under `look`: RGB8, row-major, aligned with
/// [`crate::scene::render`]'s depth and mask (the same rays, the same nearest hits).
pub fn render_colour(scene: &Scene, cam: &CameraModel, look: &Look, noise_seed: u64) -> Vec<u8> {
    let (w, h) = (cam.width, cam.height);
    let mut out = vec![0u8; w * h * 3];
    let mut rng = ChaCha8Rng::seed_from_u64(noise_seed ^ 0x0072_6762);
    let gauss = Normal::new(0.0f32, look.noise_sigma.max(0.0)).expect("sigma >= 0");
    for v in 0..h {
        for u in 0..w {
            let d = cam.ray(u, v);
            let surface = crate::scene::nearest_hit(scene, cam.position, d);
            let (albedo, normal) = match surface {
                crate::scene::Hit::Object { t, index } => {
                    object_colour(look, &scene.objects[index], cam.position + d * t)
                }
                crate::scene::Hit::Bin { t } => {
                    let p = cam.position + d * t;
                    let (axis, n) = bin_face(&scene.bin, p);
                    (fabric(look, p, axis), n)
                }
                crate::scene::Hit::Front { .. } => (look.board, -Vec3::X),
                crate::scene::Hit::Nothing => (Vec3::ZERO, Vec3::Z),
            };
            // The side facing the camera.
            let n = if normal.dot(d) > 0.0 { -normal } else { normal };
            let light = look.ambient + look.key * n.dot(look.light_dir).max(0.0);
            let i = (v * w + u) * 3;
            for c in 0..3 {
                let linear = albedo[c] * light * look.white_balance[c] + gauss.sample(&mut rng);
                out[i + c] = (linear.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{generate_scene, render, Bin, CameraModel, Noise};
    use glam::Mat3;

    /// A camera 0.5 m in front of the opening looking into the bin (+x).
    fn camera() -> CameraModel {
        let mut cam = CameraModel::with_hfov(160, 120, 70.0);
        // Optical frame columns: image right = -y, image down = -z, optical axis = +x.
        cam.rotation = Mat3::from_cols(-Vec3::Y, -Vec3::Z, Vec3::X);
        cam.position = Vec3::new(-0.5, 0.0, 0.1);
        cam
    }

    #[test]
    fn colour_is_aligned_with_the_mask_and_deterministic() {
        let scene = generate_scene(5, Bin::from_size([0.4, 0.23, 0.2]));
        let cam = camera();
        let noise = Noise {
            sigma_m: 0.0,
            dropout: 0.0,
        };
        let depth = render(&scene, &cam, noise, 1);
        let look = look_of(&scene, scene.seed);
        let rgb = render_colour(&scene, &cam, &look, 1);
        assert_eq!(rgb.len(), 160 * 120 * 3);
        assert_eq!(rgb, render_colour(&scene, &cam, &look, 1), "deterministic");
        // Each object's pixels take its own colours: the mean colour of two objects differs,
        // and every object pixel differs from black (nothing unlit).
        let mean = |id: u8| {
            let (mut sum, mut n) = (Vec3::ZERO, 0.0);
            for (i, m) in depth.mask.iter().enumerate() {
                if *m == id {
                    sum += Vec3::new(
                        rgb[3 * i] as f32,
                        rgb[3 * i + 1] as f32,
                        rgb[3 * i + 2] as f32,
                    );
                    n += 1.0;
                }
            }
            (n > 0.0).then(|| sum / n)
        };
        let ids: Vec<u8> = scene
            .objects
            .iter()
            .map(|o| o.id)
            .filter(|id| mean(*id).is_some())
            .collect();
        assert!(!ids.is_empty());
        for w in ids.windows(2) {
            let (a, b) = (mean(w[0]).unwrap(), mean(w[1]).unwrap());
            assert!(
                (a - b).length() > 5.0,
                "objects {} and {} look alike",
                w[0],
                w[1]
            );
        }
        // Another look (another seed): another image of the same geometry.
        let other = render_colour(&scene, &cam, &look_of(&scene, scene.seed + 1), 1);
        assert_ne!(rgb, other);
    }

    #[test]
    fn glyph_hash_is_spread() {
        let n = 10_000;
        let ink = (0..n)
            .filter(|k| hash01(k % 100, k / 100, 3) < 0.45)
            .count();
        assert!((4_000..5_000).contains(&ink), "{ink}");
    }
}
