//! A jerk-limited joint trajectory from a state to rest at a target: ruckig (the official
//! library, from the `ruckig` crate) with six compile-time degrees of freedom, through the C
//! interface of `cpp/joint_trajectory.cpp`.
//!
//! The `ruckig` crate's own Rust wrapper instantiates ruckig for a run-time number of joints
//! and converts every vector at the boundary: about 200 heap allocations per plan (its
//! `at_time` returns three `Vec`s per sample). With the joint count fixed at six, ruckig keeps
//! everything in arrays: [`JointTrajectory::calculate`] and [`JointTrajectory::at_time`]
//! allocate nothing, in Rust or in C++. Construction allocates the one C++ object.

use std::ptr::NonNull;

#[repr(C)]
struct RawTrajectory {
    _private: [u8; 0],
}

extern "C" {
    fn dynamo_joint_trajectory_new() -> *mut RawTrajectory;
    fn dynamo_joint_trajectory_free(t: *mut RawTrajectory);
    fn dynamo_joint_trajectory_set_limits(
        t: *mut RawTrajectory,
        v_max: *const f64,
        a_max: *const f64,
        j_max: *const f64,
    );
    fn dynamo_joint_trajectory_calculate(
        t: *mut RawTrajectory,
        q: *const f64,
        dq: *const f64,
        ddq: *const f64,
        q_target: *const f64,
        duration_s: *mut f64,
    ) -> i32;
    fn dynamo_joint_trajectory_at_time(
        t: *const RawTrajectory,
        time_s: f64,
        q: *mut f64,
        dq: *mut f64,
        ddq: *mut f64,
    );
}

// The ruckig crate compiles the non-template half of ruckig (the profile steps, the brake)
// into its library, which `cpp/joint_trajectory.cpp` links against.
use ruckig as _;

/// Joint values, one per joint of the six.
pub type Joints6 = [f64; 6];

/// Why ruckig could not compute a trajectory: its `Result` code (-100 invalid input, -101
/// duration, -110 / -111 calculation; -1000 an exception inside ruckig).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("ruckig could not compute the trajectory (result {code})")]
pub struct TrajectoryError {
    /// ruckig's result code.
    pub code: i32,
}

/// One preallocated ruckig calculator, its input and its last trajectory.
pub struct JointTrajectory {
    raw: NonNull<RawTrajectory>,
}

// The C++ object is owned by this value alone and has no thread affinity.
unsafe impl Send for JointTrajectory {}

impl JointTrajectory {
    /// A calculator with these velocity, acceleration and jerk limits per joint.
    pub fn new(v_max: &Joints6, a_max: &Joints6, j_max: &Joints6) -> Self {
        // SAFETY: the constructor takes no arguments; a null return (out of memory) panics
        // here, at start-up.
        let raw = NonNull::new(unsafe { dynamo_joint_trajectory_new() })
            .expect("allocating ruckig's calculator");
        let t = Self { raw };
        // SAFETY: a live object and three arrays of six.
        unsafe {
            dynamo_joint_trajectory_set_limits(
                t.raw.as_ptr(),
                v_max.as_ptr(),
                a_max.as_ptr(),
                j_max.as_ptr(),
            )
        };
        t
    }

    /// Compute the time-optimal trajectory from (q, dq, ddq) to rest at `target`; its duration,
    /// seconds.
    pub fn calculate(
        &mut self,
        q: &Joints6,
        dq: &Joints6,
        ddq: &Joints6,
        target: &Joints6,
    ) -> Result<f64, TrajectoryError> {
        let mut duration = f64::NAN;
        // SAFETY: a live object owned by `self`, four arrays of six, one out value.
        let code = unsafe {
            dynamo_joint_trajectory_calculate(
                self.raw.as_ptr(),
                q.as_ptr(),
                dq.as_ptr(),
                ddq.as_ptr(),
                target.as_ptr(),
                &mut duration,
            )
        };
        // 0 Working, 1 Finished (ruckig's Result).
        if code == 0 || code == 1 {
            Ok(duration)
        } else {
            Err(TrajectoryError { code })
        }
    }

    /// Position, velocity and acceleration of the last computed trajectory at `time_s`
    /// (ruckig holds the end state past the duration).
    pub fn at_time(&self, time_s: f64) -> (Joints6, Joints6, Joints6) {
        let (mut q, mut dq, mut ddq) = ([0.0; 6], [0.0; 6], [0.0; 6]);
        // SAFETY: a live object, three arrays of six to write.
        unsafe {
            dynamo_joint_trajectory_at_time(
                self.raw.as_ptr(),
                time_s,
                q.as_mut_ptr(),
                dq.as_mut_ptr(),
                ddq.as_mut_ptr(),
            )
        };
        (q, dq, ddq)
    }
}

impl Drop for JointTrajectory {
    fn drop(&mut self) {
        // SAFETY: created by dynamo_joint_trajectory_new, freed once.
        unsafe { dynamo_joint_trajectory_free(self.raw.as_ptr()) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const V: Joints6 = [2.0; 6];
    const A: Joints6 = [4.0; 6];
    const J: Joints6 = [40.0; 6];

    #[test]
    fn reaches_the_target_at_rest_within_the_limits() {
        let mut t = JointTrajectory::new(&V, &A, &J);
        let q0 = [0.0, -1.5, 1.2, -1.0, -1.57, 0.3];
        let q1 = [0.4, -1.1, 1.0, -1.4, -1.2, -0.2];
        let d = t.calculate(&q0, &[0.0; 6], &[0.0; 6], &q1).unwrap();
        assert!(d > 0.2 && d < 5.0, "duration {d}");
        let (q, dq, ddq) = t.at_time(0.0);
        assert_eq!(q, q0);
        assert_eq!((dq, ddq), ([0.0; 6], [0.0; 6]));
        let (q, dq, _) = t.at_time(d);
        for j in 0..6 {
            assert!(
                (q[j] - q1[j]).abs() < 1e-9,
                "joint {j}: {} vs {}",
                q[j],
                q1[j]
            );
            assert!(dq[j].abs() < 1e-9);
        }
        // Sampled along the way: within the velocity and acceleration limits.
        for k in 0..=100 {
            let (_, dq, ddq) = t.at_time(d * k as f64 / 100.0);
            for j in 0..6 {
                assert!(dq[j].abs() <= V[j] + 1e-9 && ddq[j].abs() <= A[j] + 1e-9);
            }
        }
        // The slowest joint (0.5 rad) sets the time; the others are synchronised to it.
        let (_, dq_mid, _) = t.at_time(d / 2.0);
        assert!(dq_mid.iter().all(|v| v.abs() > 0.0));
    }

    #[test]
    fn bad_input_is_an_error_not_a_trajectory() {
        let mut t = JointTrajectory::new(&V, &A, &[0.0; 6]);
        let e = t
            .calculate(&[0.0; 6], &[0.0; 6], &[0.0; 6], &[0.1; 6])
            .unwrap_err();
        assert!(e.code < 0, "zero jerk limit: {e}");
        let mut t = JointTrajectory::new(&V, &A, &J);
        let e = t
            .calculate(&[f64::NAN; 6], &[0.0; 6], &[0.0; 6], &[0.1; 6])
            .unwrap_err();
        assert!(e.code < 0, "{e}");
    }
}
