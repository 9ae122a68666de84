//! Forward and closed-form inverse kinematics of Universal Robots arms (standard DH).
//!
//! `A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`, alpha = [pi/2, 0, 0, pi/2, -pi/2, 0],
//! a = [0, a2, a3, 0, 0, 0], d = [d1, 0, 0, d4, d5, d6].
//!
//! Inverse kinematics (after Hawkins / Keating), written out in terms of the frame-1 view
//! where joints 2-4 are a planar chain:
//! 1. wrist point `p5 = p - d6 z6`; `q1 = atan2(p5y, p5x) + pi/2 +- acos(d4 / |p5_xy|)`
//!    (none if `|p5_xy| < d4`: the target lies inside the shoulder cylinder);
//! 2. `cos q5 = (px sin q1 - py cos q1 - d4) / d6`, `q5 = +-acos`;
//! 3. `q6` from the base z axis seen in frame 6 (free when `sin q5 = 0`: the wrist singularity,
//!    then the caller's hint is used);
//! 4. `q2 + q3 + q4` from the frame-1-to-4 rotation, then the planar 2R problem for q2, q3.
//!
//! Up to 8 solutions, each normalised to (-pi, pi]. No NaN ever leaves this module: every
//! `acos` argument is range-checked (with a 1e-10 tolerance for rounding) and a solution is
//! only returned after its numbers were checked finite.

use dynamo_rt_config::DhParams;
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use std::f64::consts::{FRAC_PI_2, PI};

/// Joint vector, radians.
pub type Joints = [f64; 6];

/// Largest number of IK solutions.
pub const MAX_SOLUTIONS: usize = 8;

/// |sin q5| below this is treated as the wrist singularity (q4 and q6 axes aligned). Rounding
/// alone puts an exactly singular pose at |sin q5| ~ 1e-8 (acos near 1), so the threshold sits
/// above that; within it, poses are reproduced to ~1e-7 instead of 1e-9.
pub const WRIST_SINGULAR_EPS: f64 = 1e-7;

/// Tolerance of acos/asin arguments beyond +-1 caused by rounding.
const ACOS_TOL: f64 = 1e-10;

/// One arm's kinematic model.
#[derive(Debug, Clone, Copy)]
pub struct UrKinematics {
    /// DH parameters.
    pub dh: DhParams,
}

/// Why IK found no solution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IkFailure {
    /// The pose has a NaN or infinite number.
    NonFinitePose,
    /// The wrist point lies inside the shoulder cylinder (|p5_xy| < d4).
    InsideShoulderCylinder,
    /// The wrist cannot be placed (|cos q5| > 1) or the elbow cannot reach (|cos q3| > 1).
    OutOfReach,
}

/// The IK result: up to eight solutions, fixed capacity (no allocation).
#[derive(Debug, Clone, Copy)]
pub struct IkSolutions {
    /// Solutions; the first `len` are used.
    pub q: [Joints; MAX_SOLUTIONS],
    /// Number of solutions.
    pub len: usize,
    /// True if the pose is at the wrist singularity (q6 came from the hint).
    pub wrist_singular: bool,
}

impl IkSolutions {
    /// The used solutions.
    pub fn as_slice(&self) -> &[Joints] {
        &self.q[..self.len]
    }
}

/// Wrap an angle into (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let mut x = a % (2.0 * PI);
    if x <= -PI {
        x += 2.0 * PI;
    } else if x > PI {
        x -= 2.0 * PI;
    }
    x
}

fn safe_acos(x: f64) -> Option<f64> {
    if x.abs() <= 1.0 {
        Some(x.acos())
    } else if x.abs() <= 1.0 + ACOS_TOL {
        Some(if x > 0.0 { 0.0 } else { PI })
    } else {
        None
    }
}

impl UrKinematics {
    /// A model from DH parameters.
    pub fn new(dh: DhParams) -> Self {
        Self { dh }
    }

    fn dh_arrays(&self) -> ([f64; 6], [f64; 6], [f64; 6]) {
        let d = &self.dh;
        (
            [d.d1, 0.0, 0.0, d.d4, d.d5, d.d6],
            [0.0, d.a2, d.a3, 0.0, 0.0, 0.0],
            [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0],
        )
    }

    /// Flange pose in the base frame as a 4x4 homogeneous matrix.
    pub fn fk_matrix(&self, q: &Joints) -> Matrix4<f64> {
        self.fk_frames(q)[5]
    }

    /// Frames after each joint (T01 .. T06) as homogeneous matrices.
    pub fn fk_frames(&self, q: &Joints) -> [Matrix4<f64>; 6] {
        let (d, a, alpha) = self.dh_arrays();
        let mut t = Matrix4::identity();
        let mut out = [Matrix4::identity(); 6];
        for i in 0..6 {
            let (st, ct) = q[i].sin_cos();
            let (sa, ca) = alpha[i].sin_cos();
            t *= Matrix4::new(
                ct,
                -st * ca,
                st * sa,
                a[i] * ct, //
                st,
                ct * ca,
                -ct * sa,
                a[i] * st, //
                0.0,
                sa,
                ca,
                d[i], //
                0.0,
                0.0,
                0.0,
                1.0,
            );
            out[i] = t;
        }
        out
    }

    /// Flange pose in the base frame.
    pub fn fk(&self, q: &Joints) -> Isometry3<f64> {
        matrix_to_isometry(&self.fk_matrix(q))
    }

    /// The IK solution for a flange pose nearest `reference` (summed joint distance), each
    /// joint taken in its representation within `min..=max` closest to the reference: the
    /// arm's own branch, for a path followed in small steps. `None` if no solution lies
    /// within the limits.
    pub fn ik_nearest(
        &self,
        pose: &Isometry3<f64>,
        reference: &Joints,
        min: &Joints,
        max: &Joints,
    ) -> Option<Joints> {
        let sols = self.ik(pose, reference[5]).ok()?;
        let distance =
            |q: &Joints| -> f64 { q.iter().zip(reference).map(|(a, b)| (a - b).abs()).sum() };
        sols.as_slice()
            .iter()
            .filter_map(|s| closest_within_limits(s, reference, min, max))
            .min_by(|a, b| distance(a).total_cmp(&distance(b)))
    }

    /// All IK solutions for a flange pose (base frame), each in (-pi, pi].
    /// `q6_hint` fills the free wrist-3 angle at the wrist singularity.
    pub fn ik(&self, pose: &Isometry3<f64>, q6_hint: f64) -> Result<IkSolutions, IkFailure> {
        let t = pose.to_homogeneous();
        if !t.iter().all(|x| x.is_finite()) || !q6_hint.is_finite() {
            return Err(IkFailure::NonFinitePose);
        }
        let DhParams {
            d1,
            a2,
            a3,
            d4,
            d5,
            d6,
        } = self.dh;
        let r = t.fixed_view::<3, 3>(0, 0).into_owned();
        let p = Vector3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]);
        let z6 = r.column(2).into_owned();
        let p5 = p - d6 * z6;
        let rho = p5.x.hypot(p5.y);
        if rho < d4.abs() || rho < 1e-12 {
            return Err(IkFailure::InsideShoulderCylinder);
        }
        let phi = p5.y.atan2(p5.x);
        let Some(psi) = safe_acos(d4 / rho) else {
            return Err(IkFailure::InsideShoulderCylinder);
        };
        let mut out = IkSolutions {
            q: [[0.0; 6]; MAX_SOLUTIONS],
            len: 0,
            wrist_singular: false,
        };
        for s1 in [1.0, -1.0] {
            let q1 = phi + FRAC_PI_2 + s1 * psi;
            let (sn1, cs1) = q1.sin_cos();
            let Some(q5_abs) = safe_acos((p.x * sn1 - p.y * cs1 - d4) / d6) else {
                continue;
            };
            // Rotation of frame 6 seen from frame 1: R16 = A1(q1)^-1 R06.
            let r01 = rot_z(q1) * rot_x(FRAC_PI_2);
            let r16 = r01.transpose() * r;
            let p1 = r01.transpose() * (p - Vector3::new(0.0, 0.0, d1));
            for s5 in [1.0, -1.0] {
                let q5 = s5 * q5_abs;
                let sn5 = q5.sin();
                let singular = sn5.abs() < WRIST_SINGULAR_EPS;
                let q6 = if singular {
                    out.wrist_singular = true;
                    q6_hint
                } else {
                    // Frame-1 z axis seen in frame 6 = (s5 c6, -s5 s6, c5).
                    let w = r16.row(2);
                    (-w[1] / sn5).atan2(w[0] / sn5)
                };
                // R14 = R16 R46^T with R46 = Rz(q5) Rx(-pi/2) Rz(q6).
                let r46 = rot_z(q5) * rot_x(-FRAC_PI_2) * rot_z(q6);
                let r14 = r16 * r46.transpose();
                let q234 = r14[(1, 0)].atan2(r14[(0, 0)]);
                let p46 = Vector3::new(-d6 * sn5, d6 * q5.cos(), d5);
                let p14 = p1 - r14 * p46;
                let (x, y) = (p14.x, p14.y);
                let Some(q3_abs) = safe_acos((x * x + y * y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3))
                else {
                    continue;
                };
                for s3 in [1.0, -1.0] {
                    let q3 = s3 * q3_abs;
                    let q2 = y.atan2(x) - (a3 * q3.sin()).atan2(a2 + a3 * q3.cos());
                    let q4 = q234 - q2 - q3;
                    let sol = [q1, q2, q3, q4, q5, q6].map(wrap_pi);
                    if sol.iter().all(|v| v.is_finite()) && out.len < MAX_SOLUTIONS {
                        out.q[out.len] = sol;
                        out.len += 1;
                    }
                    if q3_abs == 0.0 || q3_abs == PI {
                        break; // elbow fully stretched or folded: one solution, not two
                    }
                }
            }
        }
        if out.len == 0 {
            return Err(IkFailure::OutOfReach);
        }
        Ok(out)
    }
}

fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// A homogeneous matrix (rigid) as an isometry.
pub fn matrix_to_isometry(t: &Matrix4<f64>) -> Isometry3<f64> {
    let r = t.fixed_view::<3, 3>(0, 0).into_owned();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Isometry3::from_parts(Translation3::new(t[(0, 3)], t[(1, 3)], t[(2, 3)]), rot)
}

/// A pose from a translation (m) and a rotation vector (rad), UR's pose convention.
pub fn pose_from_xyz_rotvec(xyz: [f64; 3], rotvec: [f64; 3]) -> Isometry3<f64> {
    Isometry3::new(Vector3::from(xyz), Vector3::from(rotvec))
}

/// A pose as translation (m) and rotation vector (rad).
pub fn pose_to_xyz_rotvec(pose: &Isometry3<f64>) -> ([f64; 3], [f64; 3]) {
    let t = pose.translation.vector;
    let rv = pose.rotation.scaled_axis();
    ([t.x, t.y, t.z], [rv.x, rv.y, rv.z])
}

/// For a solution in (-pi, pi], the representation within [min, max] (per joint) closest to
/// `reference`; `None` if some joint has no representation within its limits.
pub fn closest_within_limits(
    q: &Joints,
    reference: &Joints,
    min: &Joints,
    max: &Joints,
) -> Option<Joints> {
    let mut out = [0.0; 6];
    for j in 0..6 {
        let mut best: Option<f64> = None;
        for k in -2..=2 {
            let v = q[j] + k as f64 * 2.0 * PI;
            if v >= min[j] - 1e-12 && v <= max[j] + 1e-12 {
                let better = match best {
                    None => true,
                    Some(b) => (v - reference[j]).abs() < (b - reference[j]).abs(),
                };
                if better {
                    best = Some(v);
                }
            }
        }
        out[j] = best?;
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dynamo_rt_config::UrModel;
    use rand::{RngExt, SeedableRng};

    fn ur16e() -> UrKinematics {
        UrKinematics::new(UrModel::Ur16e.dh())
    }

    #[test]
    fn zero_pose_matches_ur16e_table() {
        let p = ur16e().fk(&[0.0; 6]).translation.vector;
        assert!((p.x + 0.8384).abs() < 1e-12, "{p}");
        assert!((p.y + 0.2907).abs() < 1e-12, "{p}");
        assert!((p.z - 0.06085).abs() < 1e-12, "{p}");
    }

    fn pose_error(a: &Matrix4<f64>, b: &Matrix4<f64>) -> (f64, f64) {
        let dp = (a.fixed_view::<3, 1>(0, 3) - b.fixed_view::<3, 1>(0, 3)).norm();
        let ra = a.fixed_view::<3, 3>(0, 0);
        let rb = b.fixed_view::<3, 3>(0, 0);
        let rel = ra.transpose() * rb;
        let cos = ((rel.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        // acos is ill-conditioned near 0: use the skew part for small angles.
        let skew = Vector3::new(
            rel[(2, 1)] - rel[(1, 2)],
            rel[(0, 2)] - rel[(2, 0)],
            rel[(1, 0)] - rel[(0, 1)],
        )
        .norm()
            / 2.0;
        (dp, if cos > 0.9 { skew.asin() } else { cos.acos() })
    }

    #[test]
    fn fk_ik_round_trip_10000_random() {
        let kin = ur16e();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut found = 0;
        for _ in 0..10_000 {
            let q: Joints = std::array::from_fn(|_| rng.random_range(-PI..PI));
            let t = kin.fk_matrix(&q);
            let sols = kin
                .ik(&matrix_to_isometry(&t), q[5])
                .expect("reachable by construction");
            let mut has_original = false;
            for s in sols.as_slice() {
                let (dp, dr) = pose_error(&kin.fk_matrix(s), &t);
                assert!(dp < 1e-9 && dr < 1e-9, "q={q:?} sol={s:?} dp={dp} dr={dr}");
                let same = s.iter().zip(&q).all(|(a, b)| wrap_pi(a - b).abs() < 1e-6);
                has_original |= same;
            }
            if has_original {
                found += 1;
            } else {
                panic!("original {q:?} not among {:?}", sols.as_slice());
            }
        }
        assert_eq!(found, 10_000);
    }

    #[test]
    fn shoulder_cylinder_and_out_of_reach_are_statuses() {
        let kin = ur16e();
        let inside = pose_from_xyz_rotvec([0.0, 0.05, 0.5], [0.0, 0.0, 0.0]);
        assert_eq!(
            kin.ik(&inside, 0.0).unwrap_err(),
            IkFailure::InsideShoulderCylinder
        );
        let far = pose_from_xyz_rotvec([3.0, 0.0, 0.2], [0.0, 1.0, 0.0]);
        assert_eq!(kin.ik(&far, 0.0).unwrap_err(), IkFailure::OutOfReach);
        let nan = pose_from_xyz_rotvec([f64::NAN, 0.0, 0.2], [0.0, 1.0, 0.0]);
        assert_eq!(kin.ik(&nan, 0.0).unwrap_err(), IkFailure::NonFinitePose);
    }

    #[test]
    fn exact_wrist_singularity_uses_hint_and_reproduces_pose() {
        let kin = ur16e();
        let q = [0.3, -1.2, 1.4, -0.7, 0.0, 0.0];
        let t = kin.fk_matrix(&q);
        let sols = kin.ik(&matrix_to_isometry(&t), 0.25).unwrap();
        assert!(sols.wrist_singular);
        for s in sols.as_slice() {
            assert!(s.iter().all(|v| v.is_finite()));
            let (dp, dr) = pose_error(&kin.fk_matrix(s), &t);
            assert!(dp < 1e-6 && dr < 1e-6, "{s:?} {dp} {dr}");
            if s[4].sin().abs() < WRIST_SINGULAR_EPS {
                assert!((s[5] - 0.25).abs() < 1e-12, "free q6 takes the hint: {s:?}");
            }
        }
    }

    #[test]
    fn limits_pick_closest_representation() {
        let min = [-2.0 * PI; 6];
        let max = [2.0 * PI; 6];
        let q = [3.0, -3.0, 0.1, 0.0, 1.0, -1.0];
        let reference = [-3.0, 3.0, 0.0, 6.0, 1.0, -1.0];
        let out = closest_within_limits(&q, &reference, &min, &max).unwrap();
        assert!((out[0] - (3.0 - 2.0 * PI)).abs() < 1e-12);
        assert!((out[1] - (-3.0 + 2.0 * PI)).abs() < 1e-12);
        assert!((out[3] - 2.0 * PI).abs() < 1e-12);
        let tight = [-0.5; 6];
        assert!(closest_within_limits(&q, &reference, &tight, &[0.5; 6]).is_none());
    }
}
