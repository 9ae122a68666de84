//! Arm and tool clearance against the pod.
//!
//! The pod is modelled in the bin frame (`dynamo_rt_config::cell`: x into the bin from its
//! opening at x = 0, z up from its floor): the bin's interior is free, and around it five
//! solid slabs `pod_margin_m` thick stand for the back plane, the shelf below, the shelf above
//! and the two neighbouring dividers. The slabs start at the opening's plane (x = 0), so the
//! arm may move freely in front of the pod but must enter through the bin's own opening; the
//! neighbouring bins count as solid (an arm link has no business in them).
//!
//! Links are checked two ways:
//! - the arm's links (upper arm, forearm, the three wrist housings) as capsules, a segment
//!   with a radius, sampled every 5 mm: conservative at their round ends, which never come
//!   near the pod before the tool does;
//! - the tool's parts (EPick body, rod, cup) as flat-ended cylinders, because the cup's face
//!   touches the object and the body's front face stops 73 mm behind it: rings of points
//!   around the axis every 5 mm and the two end discs, each tested against the slabs grown by
//!   the clearance. A capsule bound rejects far-away parts first.
//!
//! A link "hits" a wall when it comes closer than `clearance_m`; the first (link, wall) found
//! is reported, in link order from the tool tip to the shoulder.

use nalgebra::{Isometry3, Point3, Vector3};

/// An axis-aligned box (bin frame), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Lower corner.
    pub min: Vector3<f64>,
    /// Upper corner.
    pub max: Vector3<f64>,
}

impl Aabb {
    /// Euclidean distance from a point to the box (0 inside).
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        let d = Vector3::new(
            (self.min.x - p.x).max(0.0).max(p.x - self.max.x),
            (self.min.y - p.y).max(0.0).max(p.y - self.max.y),
            (self.min.z - p.z).max(0.0).max(p.z - self.max.z),
        );
        d.norm()
    }

    /// Whether this box and the box `[lo - margin, hi + margin]` overlap.
    pub fn overlaps_grown(&self, lo: &Vector3<f64>, hi: &Vector3<f64>, margin: f64) -> bool {
        (0..3).all(|i| lo[i] - margin <= self.max[i] && hi[i] + margin >= self.min[i])
    }
}

/// The pod's solid parts around the bin, in [`PodWalls::boxes`] order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Wall {
    /// The back plane, opposite the opening.
    Back,
    /// The bin's floor (the shelf plate below).
    Floor,
    /// The bin's ceiling (the shelf plate above).
    Ceiling,
    /// The divider toward bin -y.
    SideMinusY,
    /// The divider toward bin +y.
    SidePlusY,
}

impl Wall {
    /// Every wall, in [`PodWalls::boxes`] order.
    pub const ALL: [Wall; 5] = [
        Wall::Back,
        Wall::Floor,
        Wall::Ceiling,
        Wall::SideMinusY,
        Wall::SidePlusY,
    ];

    /// Snake-case name for tables and manifests.
    pub fn name(self) -> &'static str {
        match self {
            Wall::Back => "back",
            Wall::Floor => "floor",
            Wall::Ceiling => "ceiling",
            Wall::SideMinusY => "side_-y",
            Wall::SidePlusY => "side_+y",
        }
    }
}

/// A capsule (segment with radius) or a flat-ended cylinder, base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkShape {
    /// Axis start.
    pub a: Vector3<f64>,
    /// Axis end.
    pub b: Vector3<f64>,
    /// Radius, metres.
    pub radius: f64,
    /// Flat ends (a cylinder) instead of round ones (a capsule).
    pub flat_ends: bool,
}

/// The pod around one bin, with the transform from the base frame into the bin frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PodWalls {
    /// Base frame -> bin frame.
    pub bin_from_base: Isometry3<f64>,
    /// The slabs, bin frame, [`Wall::ALL`] order.
    pub boxes: [Aabb; 5],
}

/// Axial spacing of the samples on a link, metres.
const SAMPLE_STEP_M: f64 = 0.005;
/// Points per ring of a cylinder's surface.
const RING_POINTS: usize = 16;

impl PodWalls {
    /// The pod around a bin of interior `size` = (depth, width, height) placed at
    /// `base_from_bin`, its solid parts `margin` thick.
    pub fn new(base_from_bin: Isometry3<f64>, size: [f64; 3], margin: f64) -> Self {
        let (d, hw, h) = (size[0], size[1] * 0.5, size[2]);
        let m = margin;
        let b = |min: [f64; 3], max: [f64; 3]| Aabb {
            min: Vector3::from(min),
            max: Vector3::from(max),
        };
        Self {
            bin_from_base: base_from_bin.inverse(),
            boxes: [
                b([d, -hw - m, -m], [d + m, hw + m, h + m]),
                b([0.0, -hw - m, -m], [d + m, hw + m, 0.0]),
                b([0.0, -hw - m, h], [d + m, hw + m, h + m]),
                b([0.0, -hw - m, -m], [d + m, -hw, h + m]),
                b([0.0, hw, -m], [d + m, hw + m, h + m]),
            ],
        }
    }

    /// The first wall among `walls` (a bit per [`Wall::ALL`] index) a bin-frame point is
    /// closer than `limit` to.
    fn wall_near(&self, walls: u8, p_bin: &Vector3<f64>, limit: f64) -> Option<usize> {
        (0..self.boxes.len())
            .find(|&i| walls & (1 << i) != 0 && self.boxes[i].distance(p_bin) < limit)
    }

    /// The first sample k of `0..=steps` at which `a + axis * (k / steps) (+ offset)` is closer
    /// than `limit` to wall `w`. Samples that cannot be are skipped: the distance to a box
    /// changes by at most the distance moved, one step per sample, so from a sample at
    /// distance d the next `floor((d - limit) / step) - 1` cannot come within `limit` (the one
    /// after them is checked, a whole step of margin against rounding). The samples checked
    /// are computed exactly as a plain loop over every sample computes them.
    fn first_sample_near(
        &self,
        w: usize,
        (a, axis, steps): (&Vector3<f64>, &Vector3<f64>, usize),
        offset: Option<&Vector3<f64>>,
        limit: f64,
    ) -> Option<usize> {
        let step_m = axis.norm() / steps as f64;
        let wall = &self.boxes[w];
        let mut k = 0;
        while k <= steps {
            let c = a + axis * (k as f64 / steps as f64);
            let d = match offset {
                Some(o) => wall.distance(&(c + o)),
                None => wall.distance(&c),
            };
            if d < limit {
                return Some(k);
            }
            let skip = ((d - limit) / step_m).floor();
            if !skip.is_finite() {
                // A point that does not move (step 0), or NaN: no later sample differs.
                return None;
            }
            k = k.saturating_add((skip as usize).max(1));
        }
        None
    }

    /// The first wall the link comes closer than `clearance` to, if any: sampled every
    /// [`SAMPLE_STEP_M`] along the axis (a capsule of radius + clearance first; for a cylinder
    /// then its surface rings and end discs), the first sample in axis order, walls in
    /// [`Wall::ALL`] order at the same sample.
    pub fn first_hit(&self, link: &LinkShape, clearance: f64) -> Option<Wall> {
        let a = self.bin_from_base * Point3::from(link.a);
        let b = self.bin_from_base * Point3::from(link.b);
        let (a, b) = (a.coords, b.coords);
        let axis = b - a;
        let len = axis.norm();
        let steps = ((len / SAMPLE_STEP_M).ceil() as usize).clamp(1, 512);
        let bound = link.radius + clearance;
        // Only the walls the link's bounding box, grown by the bound, overlaps can come within
        // the bound of a point on it (every point of the link lies in that box): the others
        // are skipped, most links touch none.
        let (lo, hi) = (a.inf(&b), a.sup(&b));
        let mut near_walls = [0usize; 5];
        let mut n_walls = 0;
        for (i, wall) in self.boxes.iter().enumerate() {
            if wall.overlaps_grown(&lo, &hi, bound) {
                near_walls[n_walls] = i;
                n_walls += 1;
            }
        }
        let near_walls = &near_walls[..n_walls];
        let samples = (&a, &axis, steps);
        // The earliest (sample, then wall order) among several scans.
        let earliest = |best: Option<(usize, usize)>, k: Option<usize>, w: usize| match (best, k) {
            (Some((bk, _)), Some(k)) if k < bk => Some((k, w)),
            (None, Some(k)) => Some((k, w)),
            _ => best,
        };
        // The capsule bound: no axis point within radius + clearance of a wall means clear.
        let mut first = None;
        for &w in near_walls {
            first = earliest(first, self.first_sample_near(w, samples, None, bound), w);
        }
        let (_, w) = first?;
        if !link.flat_ends || len < 1e-9 {
            return Some(Wall::ALL[w]);
        }
        // A cylinder: its lateral surface in rings, and its two end discs.
        let u = axis / len;
        let helper = if u.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let e1 = u.cross(&helper).normalize();
        let e2 = u.cross(&e1);
        let ring_offset = |i: usize, r: f64| {
            let t = i as f64 * std::f64::consts::TAU / RING_POINTS as f64;
            (e1 * t.cos() + e2 * t.sin()) * r
        };
        // The lateral rings: the first sample, then ring point, then wall.
        let mut first = None;
        for i in 0..RING_POINTS {
            let o = ring_offset(i, link.radius);
            for &w in near_walls {
                first = earliest(
                    first,
                    self.first_sample_near(w, samples, Some(&o), clearance),
                    w,
                );
            }
        }
        if let Some((_, w)) = first {
            return Some(Wall::ALL[w]);
        }
        let mask = near_walls.iter().fold(0u8, |m, &i| m | 1 << i);
        for c in [a, b] {
            if let Some(w) = self.wall_near(mask, &c, clearance) {
                return Some(Wall::ALL[w]);
            }
            for i in 0..RING_POINTS {
                let p = c + ring_offset(i, link.radius * 0.5);
                if let Some(w) = self.wall_near(mask, &p, clearance) {
                    return Some(Wall::ALL[w]);
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pod() -> PodWalls {
        // A bin 0.15 deep, 0.22 wide, 0.22 tall, its frame equal to the base frame.
        PodWalls::new(Isometry3::identity(), [0.15, 0.22, 0.22], 0.5)
    }

    fn cyl(a: [f64; 3], b: [f64; 3], r: f64) -> LinkShape {
        LinkShape {
            a: Vector3::from(a),
            b: Vector3::from(b),
            radius: r,
            flat_ends: true,
        }
    }

    #[test]
    fn tool_through_the_opening_is_clear_and_into_a_wall_is_not() {
        let p = pod();
        // Along the bin axis at mid height: clear up to the back, not through it.
        assert_eq!(
            p.first_hit(&cyl([-0.3, 0.0, 0.11], [0.1, 0.0, 0.11], 0.0385), 0.005),
            None
        );
        assert_eq!(
            p.first_hit(&cyl([-0.3, 0.0, 0.11], [0.16, 0.0, 0.11], 0.0385), 0.005),
            Some(Wall::Back)
        );
        // A 38.5 mm body 30 mm above the floor, inside the bin: hits the floor.
        assert_eq!(
            p.first_hit(&cyl([0.02, 0.0, 0.03], [0.1, 0.0, 0.03], 0.0385), 0.005),
            Some(Wall::Floor)
        );
        // The same body in front of the pod (x < 0): clear, the pod face starts at x = 0.
        assert_eq!(
            p.first_hit(&cyl([-0.2, 0.0, 0.03], [-0.06, 0.0, 0.03], 0.0385), 0.005),
            None
        );
        // Beside the opening, entering a neighbouring bin: the divider.
        assert_eq!(
            p.first_hit(&cyl([-0.2, 0.2, 0.11], [0.05, 0.2, 0.11], 0.02), 0.005),
            Some(Wall::SidePlusY)
        );
    }

    /// `first_hit` without the bounding-box pruning and with plain distances: every wall at
    /// every sample, as the check was first written.
    fn first_hit_unpruned(p: &PodWalls, link: &LinkShape, clearance: f64) -> Option<Wall> {
        let near =
            |q: &Vector3<f64>, limit: f64| p.boxes.iter().position(|w| w.distance(q) < limit);
        let a = (p.bin_from_base * Point3::from(link.a)).coords;
        let b = (p.bin_from_base * Point3::from(link.b)).coords;
        let axis = b - a;
        let len = axis.norm();
        let steps = ((len / SAMPLE_STEP_M).ceil() as usize).clamp(1, 512);
        let bound = link.radius + clearance;
        let w = (0..=steps).find_map(|k| near(&(a + axis * (k as f64 / steps as f64)), bound))?;
        if !link.flat_ends || len < 1e-9 {
            return Some(Wall::ALL[w]);
        }
        let u = axis / len;
        let helper = if u.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let e1 = u.cross(&helper).normalize();
        let e2 = u.cross(&e1);
        let ring = |c: Vector3<f64>, r: f64| {
            (0..RING_POINTS).map(move |i| {
                let t = i as f64 * std::f64::consts::TAU / RING_POINTS as f64;
                c + (e1 * t.cos() + e2 * t.sin()) * r
            })
        };
        for k in 0..=steps {
            for q in ring(a + axis * (k as f64 / steps as f64), link.radius) {
                if let Some(w) = near(&q, clearance) {
                    return Some(Wall::ALL[w]);
                }
            }
        }
        for c in [a, b] {
            if let Some(w) = near(&c, clearance) {
                return Some(Wall::ALL[w]);
            }
            for q in ring(c, link.radius * 0.5) {
                if let Some(w) = near(&q, clearance) {
                    return Some(Wall::ALL[w]);
                }
            }
        }
        None
    }

    #[test]
    fn pruning_by_bounding_box_changes_no_answer() {
        let p = pod();
        // Random links around and into the bin, thick and thin, capsules and cylinders.
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut next = move || rng.random::<f64>();
        let mut hits = 0;
        for _ in 0..4000 {
            let mut pt = || [next() * 0.6 - 0.35, next() * 0.6 - 0.3, next() * 0.5 - 0.15];
            let link = LinkShape {
                a: Vector3::from(pt()),
                b: Vector3::from(pt()),
                radius: next() * 0.06,
                flat_ends: next() < 0.5,
            };
            let clearance = next() * 0.01;
            let want = first_hit_unpruned(&p, &link, clearance);
            assert_eq!(p.first_hit(&link, clearance), want, "{link:?} {clearance}");
            hits += want.is_some() as usize;
        }
        assert!(
            (500..3500).contains(&hits),
            "both outcomes exercised: {hits} hits"
        );
    }

    #[test]
    fn flat_cylinder_end_is_not_a_capsule() {
        let p = pod();
        // The cup face 12 mm from the back wall: a capsule of radius 20 mm would reach it, the
        // flat cup does not.
        let cup = cyl([0.118, 0.0, 0.11], [0.138, 0.0, 0.11], 0.02);
        assert_eq!(p.first_hit(&cup, 0.005), None);
        assert_eq!(
            p.first_hit(
                &LinkShape {
                    flat_ends: false,
                    ..cup
                },
                0.005
            ),
            Some(Wall::Back)
        );
    }

    #[test]
    fn walls_follow_the_bin_placement() {
        // The original cell's orientation: bin x = base -x, bin z = base -z.
        let rot =
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI);
        let base_from_bin =
            Isometry3::from_parts(nalgebra::Translation3::new(-0.64, -0.22, 0.70), rot);
        let p = PodWalls::new(base_from_bin, [0.15, 0.22, 0.22], 0.5);
        // In the base frame the bin extends toward -x and its floor is at base z 0.70.
        let inside = cyl([-0.5, -0.22, 0.59], [-0.7, -0.22, 0.59], 0.02);
        assert_eq!(p.first_hit(&inside, 0.005), None);
        let low = cyl([-0.5, -0.22, 0.69], [-0.7, -0.22, 0.69], 0.02);
        assert_eq!(p.first_hit(&low, 0.005), Some(Wall::Floor));
    }
}
