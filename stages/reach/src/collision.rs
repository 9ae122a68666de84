//! Tool and wrist clearance against the bin walls.
//!
//! The bin is its interior box (base frame) with five walls of the configured thickness
//! around it; the face toward -x is open. The arm's last links are capsules (a segment with a
//! radius): the EPick body from the flange to just short of the cup, the cup itself, and the
//! wrist from wrist 2 to the flange. A capsule collides with a wall when the segment's
//! distance to the wall box is below its radius (segment sampled every 5 mm, exact point-box
//! distance at each sample).

use nalgebra::Vector3;

/// An axis-aligned box, base frame, metres.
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
}

/// A capsule: segment a-b with a radius.
#[derive(Debug, Clone, Copy)]
pub struct Capsule {
    /// Segment start.
    pub a: Vector3<f64>,
    /// Segment end.
    pub b: Vector3<f64>,
    /// Radius, metres.
    pub radius: f64,
}

/// The five walls of a bin whose interior is `[min, max]`, open toward -x.
pub fn bin_walls(center: [f64; 3], size: [f64; 3], wall: f64) -> [Aabb; 5] {
    let c = Vector3::from(center);
    let h = Vector3::from(size) * 0.5;
    let (lo, hi) = (c - h, c + h);
    let w = wall;
    [
        // back (+x)
        Aabb {
            min: Vector3::new(hi.x, lo.y - w, lo.z - w),
            max: Vector3::new(hi.x + w, hi.y + w, hi.z + w),
        },
        // floor
        Aabb {
            min: Vector3::new(lo.x, lo.y - w, lo.z - w),
            max: Vector3::new(hi.x + w, hi.y + w, lo.z),
        },
        // ceiling
        Aabb {
            min: Vector3::new(lo.x, lo.y - w, hi.z),
            max: Vector3::new(hi.x + w, hi.y + w, hi.z + w),
        },
        // -y side
        Aabb {
            min: Vector3::new(lo.x, lo.y - w, lo.z - w),
            max: Vector3::new(hi.x + w, lo.y, hi.z + w),
        },
        // +y side
        Aabb {
            min: Vector3::new(lo.x, hi.y, lo.z - w),
            max: Vector3::new(hi.x + w, hi.y + w, hi.z + w),
        },
    ]
}

/// The walls of [`bin_walls`], in its order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Wall {
    /// The back wall, opposite the opening.
    Back,
    /// The floor.
    Floor,
    /// The ceiling (the shelf above).
    Ceiling,
    /// The side wall toward -y.
    SideMinusY,
    /// The side wall toward +y.
    SidePlusY,
}

impl Wall {
    /// Every wall, in [`bin_walls`] order.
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

/// True if the capsule comes closer than its radius to any wall.
pub fn capsule_hits(capsule: &Capsule, walls: &[Aabb]) -> bool {
    first_wall_hit(capsule, walls).is_some()
}

/// The first wall (index into `walls`) the capsule comes closer than its radius to, sampling
/// the segment from `a` to `b`.
pub fn first_wall_hit(capsule: &Capsule, walls: &[Aabb]) -> Option<usize> {
    let len = (capsule.b - capsule.a).norm();
    let steps = ((len / 0.005).ceil() as usize).clamp(1, 256);
    for k in 0..=steps {
        let p = capsule.a + (capsule.b - capsule.a) * (k as f64 / steps as f64);
        if let Some(i) = walls.iter().position(|w| w.distance(&p) < capsule.radius) {
            return Some(i);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capsule_inside_the_opening_is_clear_and_through_a_wall_is_not() {
        let walls = bin_walls([0.75, 0.0, 0.3], [0.3, 0.4, 0.25], 0.01);
        let clear = Capsule {
            a: Vector3::new(0.4, 0.0, 0.3),
            b: Vector3::new(0.7, 0.0, 0.3),
            radius: 0.04,
        };
        assert!(!capsule_hits(&clear, &walls));
        let floor = Capsule {
            a: Vector3::new(0.7, 0.0, 0.3),
            b: Vector3::new(0.7, 0.0, 0.19),
            radius: 0.04,
        };
        assert!(capsule_hits(&floor, &walls));
        let back = Capsule {
            a: Vector3::new(0.7, 0.0, 0.3),
            b: Vector3::new(0.95, 0.0, 0.3),
            radius: 0.01,
        };
        assert!(capsule_hits(&back, &walls));
    }
}
