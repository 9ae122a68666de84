//! Procedural warehouse bin scenes and their ray-cast depth frames.
//!
//! Everything here is in the bin frame (`dynamo_rt_config::cell`): x into the bin from its
//! opening at x = 0, z up from the floor at z = 0. A scene holds 1-3 of the original
//! DYNAMO-GRASP objects ([`CATALOGUE`]: six cylinders, four cuboids, with their five weight
//! variants), one object 5 %, two 50 %, three 45 % of the time, as the original spawns them.
//! [`generate_scene`] places them by rejection sampling in a stable resting pose (a cuboid
//! face down, a cylinder standing or lying) on the floor or on the flat top of another
//! object, with a random yaw, never interpenetrating: scenes the capture stage can show
//! without physics. The simulator drops the same objects in random orientations instead and
//! lets physics settle them, as the original does.
//!
//! Rendering casts one ray per pixel from the camera: the nearest hit among objects, the bin
//! interior walls (back, floor, ceiling, sides) and the pod front around the opening gives the
//! depth along the optical axis and the instance id. Everything is deterministic per seed.

use glam::{Mat3, Vec3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Instance ids of the objects (the mask value); 0 is background.
pub const FIRST_OBJECT_ID: u8 = 1;

/// Object geometry in its local frame (cylinder axis = local z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Box with half extents, metres.
    Cuboid {
        /// Half extents along local x, y, z.
        half: Vec3,
    },
    /// Cylinder along local z.
    Cylinder {
        /// Radius, metres.
        radius: f32,
        /// Half height, metres.
        half_height: f32,
    },
}

/// One object of the original's object set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CatalogueObject {
    /// The original's model name.
    pub name: &'static str,
    /// Geometry.
    pub shape: Shape,
    /// Mass of the lightest of its five weight variants, kilograms.
    pub mass_kg: f32,
}

const fn cylinder(name: &'static str, radius: f32, height: f32, mass_kg: f32) -> CatalogueObject {
    CatalogueObject {
        name,
        shape: Shape::Cylinder {
            radius,
            half_height: height * 0.5,
        },
        mass_kg,
    }
}

const fn cuboid(name: &'static str, x: f32, y: f32, z: f32, mass_kg: f32) -> CatalogueObject {
    CatalogueObject {
        name,
        shape: Shape::Cuboid {
            half: Vec3::new(x * 0.5, y * 0.5, z * 0.5),
        },
        mass_kg,
    }
}

/// The original DYNAMO-GRASP object set (`assets/urdf_models/models/*_1/model.urdf`: collision
/// geometry and mass of the first weight variant; the others weigh 5, 10, 15 and 20 g more).
pub const CATALOGUE: [CatalogueObject; 10] = [
    cylinder("orange_cylinder", 0.0334, 0.107, 0.216),
    cuboid("centrum_box", 0.11, 0.055, 0.055, 0.198),
    cylinder("green_cylinder", 0.0355, 0.138, 0.296),
    cylinder("small_health_bottle", 0.0282, 0.099, 0.108),
    cuboid("pizza_cutter", 0.135, 0.105, 0.077, 0.222),
    cylinder("calcium_bottle", 0.0403, 0.135, 0.592),
    cylinder("kyolic_bottle", 0.03915, 0.107, 0.214),
    cuboid("realsense_box", 0.165, 0.096, 0.052, 0.110),
    cylinder("cream_cylinder", 0.0463, 0.108, 0.510),
    cuboid("honey_box", 0.148, 0.059, 0.056, 0.400),
];

/// Extra mass of the weight variants over the first, kilograms.
pub const WEIGHT_VARIANTS_KG: [f32; 5] = [0.0, 0.005, 0.010, 0.015, 0.020];

/// Cumulative probabilities of 1, 2 and 3 objects in a scene (the original's [0.05, 0.55, 1]).
pub const OBJECT_COUNT_CDF: [f64; 3] = [0.05, 0.55, 1.0];

/// Draw the number of objects and which ones (distinct), each with a weight variant.
pub fn draw_objects(rng: &mut ChaCha8Rng) -> Vec<(CatalogueObject, f32)> {
    let u: f64 = rng.random();
    let count = OBJECT_COUNT_CDF.iter().position(|&p| u < p).unwrap_or(2) + 1;
    let mut pool: Vec<usize> = (0..CATALOGUE.len()).collect();
    (0..count)
        .map(|_| {
            let k = pool.remove(rng.random_range(0..pool.len()));
            let variant = WEIGHT_VARIANTS_KG[rng.random_range(0..WEIGHT_VARIANTS_KG.len())];
            (CATALOGUE[k], CATALOGUE[k].mass_kg + variant)
        })
        .collect()
}

/// One object in the bin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneObject {
    /// Instance id in the mask.
    pub id: u8,
    /// The catalogue name.
    pub name: &'static str,
    /// Geometry.
    pub shape: Shape,
    /// Orientation, local -> base.
    pub rotation: Mat3,
    /// Centre in the base frame, metres.
    pub position: Vec3,
    /// Mass in kilograms (for the simulator).
    pub mass_kg: f32,
}

/// The bin interior in the bin frame: `[0, depth] x [-width/2, width/2] x [0, height]`; the
/// face at x = 0 is open, z = 0 is the floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bin {
    /// Interior lower corner.
    pub min: Vec3,
    /// Interior upper corner.
    pub max: Vec3,
}

impl Bin {
    /// The interior of a bin of `size` = (depth, width, height), metres.
    pub fn from_size(size: [f64; 3]) -> Self {
        let s = Vec3::new(size[0] as f32, size[1] as f32, size[2] as f32);
        Self {
            min: Vec3::new(0.0, -s.y * 0.5, 0.0),
            max: Vec3::new(s.x, s.y * 0.5, s.z),
        }
    }
}

/// A generated scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Seed it was generated from.
    pub seed: u64,
    /// The bin.
    pub bin: Bin,
    /// Objects, ids 1..=n.
    pub objects: Vec<SceneObject>,
}

/// A pinhole camera placed in the base frame.
#[derive(Debug, Clone, Copy)]
pub struct CameraModel {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Camera optical frame -> base rotation (columns: image right, image down, optical axis).
    pub rotation: Mat3,
    /// Camera centre in the base frame, metres.
    pub position: Vec3,
}

impl CameraModel {
    /// The ray through pixel (u, v) in the scene frame, scaled to unit optical-axis length
    /// (so a hit's ray parameter is its depth).
    pub fn ray(&self, u: usize, v: usize) -> Vec3 {
        self.rotation
            * Vec3::new(
                (u as f32 - self.cx) / self.fx,
                (v as f32 - self.cy) / self.fy,
                1.0,
            )
    }

    /// Intrinsics for a horizontal field of view, principal point at the image centre.
    pub fn with_hfov(width: usize, height: usize, hfov_deg: f64) -> Self {
        let fx = (width as f64 / 2.0) / (hfov_deg.to_radians() / 2.0).tan();
        Self {
            width,
            height,
            fx: fx as f32,
            fy: fx as f32,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
            rotation: Mat3::IDENTITY,
            position: Vec3::ZERO,
        }
    }
}

/// Rendering noise.
#[derive(Debug, Clone, Copy)]
pub struct Noise {
    /// Gaussian depth noise sigma, metres.
    pub sigma_m: f32,
    /// Fraction of pixels reading invalid (0).
    pub dropout: f32,
}

/// A rendered frame: depth in metres (0 = no return) and instance ids.
#[derive(Debug, Clone)]
pub struct Rendered {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Depth along the optical axis, metres, row-major; 0 = invalid.
    pub depth_m: Vec<f32>,
    /// Instance id per pixel.
    pub mask: Vec<u8>,
}

impl Rendered {
    /// Pixels per instance id.
    pub fn pixel_counts(&self) -> [usize; 256] {
        let mut n = [0usize; 256];
        for (&m, &d) in self.mask.iter().zip(&self.depth_m) {
            if d > 0.0 {
                n[m as usize] += 1;
            }
        }
        n
    }

    /// Depth quantised to `unit_m` counts (0 stays invalid; beyond u16 range is invalid).
    pub fn depth_counts(&self, unit_m: f32) -> Vec<u16> {
        self.depth_m
            .iter()
            .map(|&d| {
                let c = (d / unit_m).round();
                if d > 0.0 && c >= 1.0 && c <= u16::MAX as f32 {
                    c as u16
                } else {
                    0
                }
            })
            .collect()
    }
}

fn rot_z(a: f32) -> Mat3 {
    Mat3::from_rotation_z(a)
}

/// Rotation taking local axis `axis` (0 = x, 1 = y, 2 = z) with `sign` to base +z.
fn align_axis_up(axis: usize, sign: f32) -> Mat3 {
    match (axis, sign > 0.0) {
        (2, true) => Mat3::IDENTITY,
        (2, false) => Mat3::from_rotation_x(std::f32::consts::PI),
        (0, true) => Mat3::from_rotation_y(-std::f32::consts::FRAC_PI_2),
        (0, false) => Mat3::from_rotation_y(std::f32::consts::FRAC_PI_2),
        (1, true) => Mat3::from_rotation_x(std::f32::consts::FRAC_PI_2),
        _ => Mat3::from_rotation_x(-std::f32::consts::FRAC_PI_2),
    }
}

impl SceneObject {
    /// Half extents of the world-axis-aligned bounding box.
    pub fn aabb_half(&self) -> Vec3 {
        let r = self.rotation;
        let abs = Mat3::from_cols(r.x_axis.abs(), r.y_axis.abs(), r.z_axis.abs());
        match self.shape {
            Shape::Cuboid { half } => abs * half,
            Shape::Cylinder {
                radius,
                half_height,
            } => {
                // Disc extents along each world axis plus the axis' own extent.
                let axis = r.z_axis;
                let disc = Vec3::new(
                    (1.0 - axis.x * axis.x).max(0.0).sqrt(),
                    (1.0 - axis.y * axis.y).max(0.0).sqrt(),
                    (1.0 - axis.z * axis.z).max(0.0).sqrt(),
                ) * radius;
                disc + axis.abs() * half_height
            }
        }
    }

    /// Height of a flat, upward-facing top (cuboid, or standing cylinder), if any.
    fn flat_top(&self) -> Option<f32> {
        let up = match self.shape {
            Shape::Cuboid { .. } => true,
            Shape::Cylinder { .. } => self.rotation.z_axis.z.abs() > 0.999,
        };
        up.then(|| self.position.z + self.aabb_half().z)
    }

    /// Ray hit distance (in units of `dir`'s length), if any, with `t > 0`.
    pub fn intersect(&self, origin: Vec3, dir: Vec3) -> Option<f32> {
        let rt = self.rotation.transpose();
        let o = rt * (origin - self.position);
        let d = rt * dir;
        match self.shape {
            Shape::Cuboid { half } => ray_box(o, d, -half, half).map(|(t0, _)| t0),
            Shape::Cylinder {
                radius,
                half_height,
            } => ray_cylinder(o, d, radius, half_height),
        }
    }
}

/// Slab test; returns (t_enter, t_exit) with t_exit > max(t_enter, 0).
fn ray_box(o: Vec3, d: Vec3, lo: Vec3, hi: Vec3) -> Option<(f32, f32)> {
    let mut t0 = f32::NEG_INFINITY;
    let mut t1 = f32::INFINITY;
    for i in 0..3 {
        if d[i].abs() < 1e-12 {
            if o[i] < lo[i] || o[i] > hi[i] {
                return None;
            }
        } else {
            let inv = 1.0 / d[i];
            let (a, b) = ((lo[i] - o[i]) * inv, (hi[i] - o[i]) * inv);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
    }
    (t1 >= t0 && t1 > 0.0 && t0 > 0.0).then_some((t0, t1))
}

fn ray_cylinder(o: Vec3, d: Vec3, r: f32, hh: f32) -> Option<f32> {
    let mut best = f32::INFINITY;
    // Side: (ox + t dx)^2 + (oy + t dy)^2 = r^2.
    let a = d.x * d.x + d.y * d.y;
    if a > 1e-12 {
        let b = 2.0 * (o.x * d.x + o.y * d.y);
        let c = o.x * o.x + o.y * o.y - r * r;
        let disc = b * b - 4.0 * a * c;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            for t in [(-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)] {
                if t > 0.0 && (o.z + t * d.z).abs() <= hh && t < best {
                    best = t;
                    break;
                }
            }
        }
    }
    // Caps.
    if d.z.abs() > 1e-12 {
        for z in [-hh, hh] {
            let t = (z - o.z) / d.z;
            if t > 0.0 && t < best {
                let p = o + d * t;
                if p.x * p.x + p.y * p.y <= r * r {
                    best = t;
                }
            }
        }
    }
    best.is_finite().then_some(best)
}

fn aabb_overlap(a: &SceneObject, b: &SceneObject, margin: f32) -> bool {
    let (ha, hb) = (a.aabb_half(), b.aabb_half());
    let d = (a.position - b.position).abs();
    d.x < ha.x + hb.x + margin && d.y < ha.y + hb.y + margin && d.z < ha.z + hb.z + margin
}

/// A catalogue object in a random stable resting orientation (a cuboid on one of its faces, a
/// cylinder standing or lying) with a random yaw.
fn resting_object(
    rng: &mut ChaCha8Rng,
    id: u8,
    kind: CatalogueObject,
    mass_kg: f32,
) -> SceneObject {
    let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
    let base = match kind.shape {
        Shape::Cuboid { .. } => {
            let axis = rng.random_range(0..3usize);
            let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            align_axis_up(axis, sign)
        }
        Shape::Cylinder { .. } => {
            if rng.random_bool(0.5) {
                Mat3::IDENTITY
            } else {
                Mat3::from_rotation_x(std::f32::consts::FRAC_PI_2)
            }
        }
    };
    SceneObject {
        id,
        name: kind.name,
        shape: kind.shape,
        rotation: rot_z(yaw) * base,
        position: Vec3::ZERO,
        mass_kg,
    }
}

/// Generate a scene deterministically from a seed.
pub fn generate_scene(seed: u64, bin: Bin) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let drawn = draw_objects(&mut rng);
    let mut objects: Vec<SceneObject> = Vec::with_capacity(drawn.len());
    let margin = 0.002;
    for (k, &(kind, mass_kg)) in drawn.iter().enumerate() {
        let id = FIRST_OBJECT_ID + k as u8;
        'attempts: for _ in 0..200 {
            let mut obj = resting_object(&mut rng, id, kind, mass_kg);
            let h = obj.aabb_half();
            let (lo, hi) = (bin.min + h + margin, bin.max - h - margin);
            if lo.x >= hi.x || lo.y >= hi.y {
                continue;
            }
            let x = rng.random_range(lo.x..hi.x);
            let y = rng.random_range(lo.y..hi.y);
            // Support: the floor, or the flat top of an object under the centre.
            let mut z_support = bin.min.z;
            for other in &objects {
                let oh = other.aabb_half();
                if let Some(top) = other.flat_top() {
                    if (x - other.position.x).abs() < oh.x * 0.6
                        && (y - other.position.y).abs() < oh.y * 0.6
                        && top > z_support
                    {
                        z_support = top;
                    }
                }
            }
            obj.position = Vec3::new(x, y, z_support + h.z + 1e-4);
            if obj.position.z + h.z > bin.max.z - margin {
                continue;
            }
            for other in &objects {
                let stacked_on = (other.flat_top().map(|t| (t - z_support).abs() < 1e-6))
                    .unwrap_or(false)
                    && (x - other.position.x).abs() < other.aabb_half().x * 0.6
                    && (y - other.position.y).abs() < other.aabb_half().y * 0.6;
                if !stacked_on && aabb_overlap(&obj, other, margin) {
                    continue 'attempts;
                }
            }
            objects.push(obj);
            break;
        }
    }
    if objects.is_empty() {
        // 200 failed attempts cannot happen for a single object in a valid bin; keep the
        // function total anyway with a centred small box.
        objects.push(SceneObject {
            id: FIRST_OBJECT_ID,
            name: "fallback_box",
            shape: Shape::Cuboid {
                half: Vec3::new(0.06, 0.03, 0.03),
            },
            rotation: Mat3::IDENTITY,
            position: (bin.min + bin.max) * 0.5 * Vec3::new(1.0, 1.0, 0.0)
                + Vec3::new(0.0, 0.0, bin.min.z + 0.0301),
            mass_kg: 0.3,
        });
    }
    Scene { seed, bin, objects }
}

/// What a camera ray meets first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hit {
    /// `scene.objects[index]` at ray parameter `t`.
    Object {
        /// Ray parameter (the depth, for a unit-z camera ray).
        t: f32,
        /// Index into `scene.objects`.
        index: usize,
    },
    /// An interior wall, the floor or the ceiling of the bin.
    Bin {
        /// Ray parameter.
        t: f32,
    },
    /// The pod front around the opening.
    Front {
        /// Ray parameter.
        t: f32,
    },
    /// Nothing (the ray leaves the scene).
    Nothing,
}

/// The nearest surface along `d` from `o`: the one hit test the depth and the colour
/// renderers share.
pub fn nearest_hit(scene: &Scene, o: Vec3, d: Vec3) -> Hit {
    let mut best = match intersect_bin(&scene.bin, o, d) {
        Some((t, true)) => Hit::Bin { t },
        Some((t, false)) => Hit::Front { t },
        None => Hit::Nothing,
    };
    let mut best_t = match best {
        Hit::Bin { t } | Hit::Front { t } => t,
        _ => f32::INFINITY,
    };
    for (index, obj) in scene.objects.iter().enumerate() {
        if let Some(t) = obj.intersect(o, d) {
            if t < best_t {
                best_t = t;
                best = Hit::Object { t, index };
            }
        }
    }
    best
}

/// Distance along `dir` to the bin and whether it is the interior (walls through the
/// opening) rather than the shelf front around it.
fn intersect_bin(bin: &Bin, o: Vec3, d: Vec3) -> Option<(f32, bool)> {
    if d.x <= 1e-9 || o.x >= bin.min.x {
        return None;
    }
    let t_front = (bin.min.x - o.x) / d.x;
    let h = o + d * t_front;
    let inside_opening = h.y > bin.min.y && h.y < bin.max.y && h.z > bin.min.z && h.z < bin.max.z;
    if !inside_opening {
        return Some((t_front, false));
    }
    // Exit of the interior box: the first far slab plane.
    let mut t_exit = (bin.max.x - o.x) / d.x;
    for i in 1..3 {
        if d[i].abs() > 1e-12 {
            let plane = if d[i] > 0.0 { bin.max[i] } else { bin.min[i] };
            t_exit = t_exit.min((plane - o[i]) / d[i]);
        }
    }
    Some((t_exit, true))
}

/// Ray-cast a scene. Depth is the optical-axis distance (the ray direction has unit camera
/// z, so the hit parameter is the depth).
pub fn render(scene: &Scene, cam: &CameraModel, noise: Noise, noise_seed: u64) -> Rendered {
    let (w, h) = (cam.width, cam.height);
    let mut depth_m = vec![0.0f32; w * h];
    let mut mask = vec![0u8; w * h];
    let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
    let gauss = Normal::new(0.0f32, noise.sigma_m.max(0.0)).expect("sigma >= 0");
    for v in 0..h {
        for u in 0..w {
            let d = cam.ray(u, v);
            let (best, id) = match nearest_hit(scene, cam.position, d) {
                Hit::Object { t, index } => (t, scene.objects[index].id),
                Hit::Bin { t } | Hit::Front { t } => (t, 0),
                Hit::Nothing => (f32::INFINITY, 0),
            };
            let i = v * w + u;
            if best.is_finite() && best > 0.0 {
                depth_m[i] = best;
                mask[i] = id;
            }
        }
    }
    // Noise and dropout in a second pass, so the geometry does not depend on the noise.
    for d in depth_m.iter_mut() {
        if *d > 0.0 {
            if noise.sigma_m > 0.0 {
                *d += gauss.sample(&mut rng);
            }
            if noise.dropout > 0.0 && rng.random::<f32>() < noise.dropout {
                *d = 0.0;
            }
        }
    }
    Rendered {
        width: w,
        height: h,
        depth_m,
        mask,
    }
}

/// Choose the target: a random object among those with at least `min_pixels` visible.
pub fn choose_target(scene: &Scene, rendered: &Rendered, min_pixels: usize) -> Option<u8> {
    let counts = rendered.pixel_counts();
    let visible: Vec<u8> = scene
        .objects
        .iter()
        .map(|o| o.id)
        .filter(|&id| counts[id as usize] >= min_pixels)
        .collect();
    if visible.is_empty() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(scene.seed ^ 0x7a76_6574);
    Some(visible[rng.random_range(0..visible.len())])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bin() -> Bin {
        Bin::from_size([0.149, 0.2275, 0.2212])
    }

    #[test]
    fn scenes_are_deterministic_and_inside_the_bin() {
        for seed in 0..200 {
            let a = generate_scene(seed, bin());
            assert_eq!(a, generate_scene(seed, bin()));
            assert!((1..=3).contains(&a.objects.len()));
            for (i, o) in a.objects.iter().enumerate() {
                let h = o.aabb_half();
                assert!(o.position.x - h.x >= a.bin.min.x && o.position.x + h.x <= a.bin.max.x);
                assert!(o.position.y - h.y >= a.bin.min.y && o.position.y + h.y <= a.bin.max.y);
                assert!(
                    o.position.z - h.z >= a.bin.min.z - 1e-4,
                    "{seed}: floats below floor"
                );
                for other in &a.objects[i + 1..] {
                    // Either disjoint boxes or resting exactly on the other's top.
                    let oh = other.aabb_half();
                    let dz = (o.position.z - other.position.z).abs();
                    let stacked = (dz - (h.z + oh.z)).abs() < 2e-4;
                    assert!(
                        stacked || !aabb_overlap(o, other, 0.0),
                        "seed {seed} overlap"
                    );
                }
            }
        }
    }

    #[test]
    fn ray_hits_box_front_face_at_expected_depth() {
        let obj = SceneObject {
            id: 1,
            name: "test_box",
            shape: Shape::Cuboid {
                half: Vec3::splat(0.05),
            },
            rotation: Mat3::IDENTITY,
            position: Vec3::new(1.0, 0.0, 0.0),
            mass_kg: 0.1,
        };
        let t = obj.intersect(Vec3::ZERO, Vec3::X).unwrap();
        assert!((t - 0.95).abs() < 1e-6);
        let cyl = SceneObject {
            shape: Shape::Cylinder {
                radius: 0.04,
                half_height: 0.1,
            },
            ..obj
        };
        let t = cyl.intersect(Vec3::ZERO, Vec3::X).unwrap();
        assert!((t - 0.96).abs() < 1e-6);
        assert!(cyl.intersect(Vec3::ZERO, -Vec3::X).is_none());
    }
}
