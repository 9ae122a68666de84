//! GRASP-OPT's approach angles (thesis chapter 5): the approach direction v of a grasp as
//! minus the surface normal turned by a roll and a pitch angle.
//!
//! Both angles are offsets from the normal approach, in the camera frame of the crop tensor:
//! roll turns about the camera's horizontal x axis, pitch about its vertical y axis, roll
//! first (`v = R_y(pitch) R_x(roll) (-n)`). Offsets rather than absolute directions keep the
//! learnt part small (zero is the normal, what DYNAMO-GRASP does) and leave the normal's fit
//! to the geometry, which [`crate::normals`] already does well.
//!
//! The simulator labels a grasp's angles by trying [`trial_offsets`] around the normal and
//! keeping the best ([`best_trial`]); the cluster stage reads a three-map model's roll and
//! pitch at the chosen cell and falls back to the normal where the maps are not confident
//! ([`predicted_approach`]).

use dynamo_contract::{CropTensor, GRID, GRID_CELLS};

/// `v` turned by `roll_rad` about x, then `pitch_rad` about y (camera frame), unit length.
pub fn tilted(v: [f32; 3], roll_rad: f32, pitch_rad: f32) -> [f32; 3] {
    let (sr, cr) = roll_rad.sin_cos();
    let (sp, cp) = pitch_rad.sin_cos();
    // R_x(roll) v
    let (x, y, z) = (v[0], cr * v[1] - sr * v[2], sr * v[1] + cr * v[2]);
    // R_y(pitch) (...)
    let out = [cp * x + sp * z, y, -sp * x + cp * z];
    let n = (out[0] * out[0] + out[1] * out[1] + out[2] * out[2]).sqrt();
    if n > 0.0 {
        [out[0] / n, out[1] / n, out[2] / n]
    } else {
        out
    }
}

/// The angle between two directions, radians (0 for identical ones, pi for opposite).
pub fn angle_between_rad(a: [f32; 3], b: [f32; 3]) -> f32 {
    let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let na = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let nb = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt();
    if na == 0.0 || nb == 0.0 {
        return 0.0;
    }
    // atan2 of |a x b| and a . b stays accurate for small angles, where acos does not.
    let c = [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ];
    (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt().atan2(dot)
}

/// The (roll, pitch) offsets the simulator tries at a labelled point, radians: the normal
/// first, then `tilt_rad` each way about each axis.
pub fn trial_offsets(tilt_rad: f32) -> [(f32, f32); 5] {
    [
        (0.0, 0.0),
        (tilt_rad, 0.0),
        (-tilt_rad, 0.0),
        (0.0, tilt_rad),
        (0.0, -tilt_rad),
    ]
}

/// The index of the best of a point's trials by score; ties go to the earlier trial, so the
/// normal wins unless a tilt does strictly better. `None` for no trials.
pub fn best_trial(scores: &[f32]) -> Option<usize> {
    let mut best: Option<usize> = None;
    for (i, &s) in scores.iter().enumerate() {
        if best.is_none_or(|b| s > scores[b]) {
            best = Some(i);
        }
    }
    best
}

/// When the roll and pitch maps count as confident, and how far they may turn the approach.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngleLimits {
    /// Largest spread (max - min) of each angle over the target cells of the 3x3
    /// neighbourhood, radians.
    pub spread_max_rad: f32,
    /// Largest angle between the predicted approach and minus the normal, radians.
    pub max_tilt_rad: f32,
}

/// Why a candidate kept the normal approach although the maps carry angles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormalFallback {
    /// The angles vary over the neighbourhood by more than the spread limit.
    Spread,
    /// The predicted approach turns further from the normal than the tilt limit.
    Tilt,
}

/// The approach at cell (row, col) from the roll map `roll` and pitch map `pitch` (each
/// [`GRID_CELLS`] long): the neighbourhood mean of each angle applied to `normal_approach`,
/// or why the normal is kept.
pub fn predicted_approach(
    t: &CropTensor,
    roll: &[f32],
    pitch: &[f32],
    row: usize,
    col: usize,
    normal_approach: [f32; 3],
    limits: &AngleLimits,
) -> Result<[f32; 3], NormalFallback> {
    let (mut n, mut sum_r, mut sum_p) = (0u32, 0.0f32, 0.0f32);
    let (mut lo_r, mut hi_r, mut lo_p, mut hi_p) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
    let mask = &t.data[3 * GRID_CELLS..4 * GRID_CELLS];
    for r in row.saturating_sub(1)..=(row + 1).min(GRID - 1) {
        for c in col.saturating_sub(1)..=(col + 1).min(GRID - 1) {
            let cell = r * GRID + c;
            let own = r == row && c == col;
            if !own && (t.valid[cell] == 0 || mask[cell] < 0.5) {
                continue;
            }
            let (a, b) = (roll[cell], pitch[cell]);
            n += 1;
            sum_r += a;
            sum_p += b;
            lo_r = lo_r.min(a);
            hi_r = hi_r.max(a);
            lo_p = lo_p.min(b);
            hi_p = hi_p.max(b);
        }
    }
    if hi_r - lo_r > limits.spread_max_rad || hi_p - lo_p > limits.spread_max_rad {
        return Err(NormalFallback::Spread);
    }
    let v = tilted(normal_approach, sum_r / n as f32, sum_p / n as f32);
    if angle_between_rad(v, normal_approach) > limits.max_tilt_rad {
        return Err(NormalFallback::Tilt);
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dynamo_contract::CropTensor;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() < 1e-5)
    }

    #[test]
    fn roll_turns_about_x_and_pitch_about_y() {
        let z = [0.0, 0.0, 1.0];
        let q = std::f32::consts::FRAC_PI_2;
        // Roll +90 deg about x takes +z to -y; pitch +90 deg about y takes +z to +x.
        assert!(close(tilted(z, q, 0.0), [0.0, -1.0, 0.0]));
        assert!(close(tilted(z, 0.0, q), [1.0, 0.0, 0.0]));
        assert!(close(tilted(z, 0.0, 0.0), z));
        let a = 0.3;
        assert!((angle_between_rad(tilted(z, a, 0.0), z) - a).abs() < 1e-5);
        assert!((angle_between_rad(tilted(z, 0.0, -a), z) - a).abs() < 1e-5);
        assert!((angle_between_rad(z, [0.0, 0.0, -1.0]) - std::f32::consts::PI).abs() < 1e-6);
    }

    #[test]
    fn ties_keep_the_normal_and_a_strictly_better_tilt_wins() {
        assert_eq!(best_trial(&[0.5, 0.5, 0.2, 0.5, 0.0]), Some(0));
        assert_eq!(best_trial(&[0.0, 0.0, 0.7, 0.7, 0.1]), Some(2));
        assert_eq!(best_trial(&[]), None);
        let o = trial_offsets(0.25);
        assert_eq!(o[0], (0.0, 0.0));
        assert!(o[1..]
            .iter()
            .all(|&(r, p)| (r.abs() + p.abs() - 0.25).abs() < 1e-6));
    }

    fn target_tensor() -> Box<CropTensor> {
        let mut t: Box<CropTensor> = dynamo_contract::boxed_zeroed();
        for cell in 0..GRID_CELLS {
            t.valid[cell] = 1;
            t.data[3 * GRID_CELLS + cell] = 1.0;
        }
        t
    }

    #[test]
    fn confident_maps_turn_the_approach_and_doubtful_ones_keep_the_normal() {
        let t = target_tensor();
        let limits = AngleLimits {
            spread_max_rad: 0.1,
            max_tilt_rad: 0.5,
        };
        let v0 = [0.0, 0.0, 1.0];
        let roll = vec![0.2f32; GRID_CELLS];
        let mut pitch = vec![-0.1f32; GRID_CELLS];
        let v = predicted_approach(&t, &roll, &pitch, 100, 100, v0, &limits).unwrap();
        assert!(close(v, tilted(v0, 0.2, -0.1)));
        // One neighbour disagrees by 0.3 rad: not confident.
        pitch[101 * GRID + 100] = 0.2;
        assert_eq!(
            predicted_approach(&t, &roll, &pitch, 100, 100, v0, &limits),
            Err(NormalFallback::Spread)
        );
        // Off the target the neighbour does not count.
        let mut t2 = target_tensor();
        t2.data[3 * GRID_CELLS + 101 * GRID + 100] = 0.0;
        assert!(predicted_approach(&t2, &roll, &pitch, 100, 100, v0, &limits).is_ok());
        // Confident but too far from the normal.
        let far = vec![0.6f32; GRID_CELLS];
        assert_eq!(
            predicted_approach(&t, &far, &far, 0, 0, v0, &limits),
            Err(NormalFallback::Tilt)
        );
    }
}
