//! Every simulator parameter in one documented place (`[sim]` tables in TOML).
//!
//! Defaults follow the original DYNAMO-GRASP simulator's code and the thesis (chapter 3.5-3.6)
//! where they state a number; where they do not, the value is ours and the comment says why.
//! The tool's geometry is the pipeline's `[tool]` and the push starts at the reach stage's
//! pre-grasp (`reach.pregrasp_distance_m`), so labels and decisions share one cell model.
//! `dynamo sim config` prints the effective values.

use serde::{Deserialize, Serialize};

/// Physics, grasp-execution and domain-randomisation parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Physics step, seconds (240 Hz: stable stacking for 55-165 mm objects in rapier).
    pub step_s: f32,
    /// Solver iterations per step (rapier's default is 4; stacks of three settle with 8).
    pub solver_iterations: usize,
    /// Spawn region of the objects' centres in the bin frame, metres: depth from the opening
    /// (the original: base_link x 0.67..0.70, 45..75 mm before the back plane) ...
    pub spawn_x_m: [f32; 2],
    /// ... across (the original: +-5 cm about the bin's middle) ...
    pub spawn_y_m: [f32; 2],
    /// ... and the lowest height above the floor (the original: world z 1.3 m, 35 mm up).
    /// Ours are raised until they overlap nothing, then dropped.
    pub spawn_z_m: f32,
    /// Longest settling, seconds (the original's cool-down: 150 frames at 60 Hz); a scene
    /// still moving after this is redrawn.
    pub settle_max_s: f32,
    /// Re-spawn check: the settled poses are placed again at rest and simulated this long ...
    pub stability_check_s: f32,
    /// ... and the objects may drift at most this much in total, metres (the original: 5.5 mm).
    pub stability_max_shift_m: f32,
    /// Every object must show at least this many pixels (the original: 1000 at fx = 914).
    pub min_visible_px: usize,
    /// At rest: every object slower than this, metres per second ...
    pub rest_speed_m_s: f32,
    /// ... and turning slower than this, radians per second.
    pub rest_angular_rad_s: f32,
    /// Consecutive steps at rest that end settling; also the window over which the target's
    /// motion is judged during a grasp.
    pub rest_steps: usize,
    /// During a grasp the target "moves" when it travelled more than this over the last
    /// `rest_steps` steps, metres: 1.5 mm over 25 ms (60 mm/s), the original's "moved more
    /// than 1 mm in the last 60 Hz frame".
    pub move_threshold_m: f32,
    /// ... or turned more than this over the window, degrees; 180 or more judges no rotation,
    /// as the original (the default, 360).
    pub move_threshold_deg: f32,
    /// Commanded cup speed along the approach, m/s (the original's DEFAULT_EE_VEL).
    pub approach_speed_m_s: f32,
    /// While the target moves, the cup pushes with `gain * (speed - target speed)`, newtons
    /// per (m/s): the original's velocity-controlled push, a force just large enough to keep
    /// the object moving at about the commanded speed (never above gain * speed, 3 N).
    pub push_gain_n_s_per_m: f32,
    /// Force ramp once the target is supported, newtons per second.
    pub ramp_n_per_s: f32,
    /// The ramp stops here, newtons (above the 22 N the poorest seal needs; the original's
    /// controller clips its effort too).
    pub max_force_n: f32,
    /// The cup's lip gives way by this much against a bin wall before the contact counts as
    /// a collision in the approach sweep, metres (the rigid parts get no allowance).
    pub cup_wall_allowance_m: f32,
    /// How far the physics bin's floor, ceiling and side walls reach out in front of the
    /// opening's plane, metres, in [0, 0.02]. The reach stage's pod and the original's pod
    /// end at that plane: 0, the default, is their geometry. 0.02 (the walls' thickness) is
    /// the bin every dataset before 2026-12-25 was labelled in; it makes a tool passing just
    /// below the floor's front edge, which the reach stage clears, a `collision`
    /// (docs/simulator.md: "The bin's front edge").
    pub wall_overhang_m: f32,
    /// Largest execution time from first contact, seconds (timeout = failure).
    pub horizon_s: f32,
    /// When the seal's required force is judged: `continuous` (the thesis, 3.4: S_deform and
    /// f_grasp at every step from the cup's current contact), or `first-contact` (the
    /// original's code: f_grasp once, from S_deform where the cup first touches, as its
    /// gripper camera measures S at the pre-grasp pose; the push then succeeds once the force
    /// reaches it while the current contact still seals, S_deform > 0.1, its
    /// `gripper_score` test).
    pub seal_judgement: SealJudgement,
    /// The original's oscillation test: the force sampled at 60 Hz, a rolling mean over 10
    /// samples, fails when it falls faster than this, newtons per sample.
    pub oscillation_drop_n: f32,
    /// Mass randomisation, +- fraction, on top of the catalogue's weight variants (0: as the
    /// original, whose five variants are the randomisation).
    pub mass_jitter: f32,
    /// Friction coefficient range of objects (the original: 0.2).
    pub friction_range: [f32; 2],
    /// Bin surface friction (the original: 0.4; rapier averages the two, as PhysX does).
    pub bin_friction: f32,
    /// Controller noise: lateral position error of the cup, standard deviation, metres.
    pub controller_position_sigma_m: f32,
    /// Controller noise: approach direction error, standard deviation, degrees.
    pub controller_angle_sigma_deg: f32,
    /// Draw the seal-force noise of the system identification (FACTS.md section 1).
    pub seal_force_noise: bool,
    /// Candidate grid spacing on the visible target surface, metres (thesis: 8 mm).
    pub grid_spacing_m: f32,
    /// Best points of the seal scorer added to the grid candidates.
    pub seal_candidates: usize,
    /// Most candidates labelled per scene (grid thinned evenly above this).
    pub max_candidates: usize,
    /// GRASP-OPT labels: every this-many-th candidate of a scene is also tried with its
    /// approach turned by `angle_tilt_deg` each way in roll and pitch, and the best trial
    /// becomes its angle label (`scenes/NNNNNN.angle.npy`); 0 tries none (the default: five
    /// trials cost five attempts).
    pub angle_every: usize,
    /// The tilt of GRASP-OPT's angle trials, degrees (ours: 15 deg, within a bellows cup's
    /// compliance; the thesis does not say how its angle labels were drawn).
    pub angle_tilt_deg: f32,
}

/// When a push's required seal force is judged ([`SimConfig::seal_judgement`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SealJudgement {
    /// From the current contact at every step (the thesis).
    Continuous,
    /// Once, from the first contact (the original's code).
    FirstContact,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            step_s: 1.0 / 240.0,
            solver_iterations: 8,
            spawn_x_m: [0.079, 0.109],
            spawn_y_m: [-0.048, 0.052],
            spawn_z_m: 0.035,
            settle_max_s: 2.5,
            stability_check_s: 0.5,
            stability_max_shift_m: 0.0055,
            min_visible_px: 1000,
            rest_speed_m_s: 0.005,
            rest_angular_rad_s: 0.05,
            rest_steps: 6,
            move_threshold_m: 0.0015,
            move_threshold_deg: 360.0,
            approach_speed_m_s: 0.15,
            push_gain_n_s_per_m: 20.0,
            ramp_n_per_s: 30.0,
            max_force_n: 30.0,
            cup_wall_allowance_m: 0.002,
            wall_overhang_m: 0.0,
            horizon_s: 3.0,
            seal_judgement: SealJudgement::Continuous,
            oscillation_drop_n: 0.8,
            mass_jitter: 0.0,
            friction_range: [0.2, 0.2],
            bin_friction: 0.4,
            controller_position_sigma_m: 0.0015,
            controller_angle_sigma_deg: 2.0,
            seal_force_noise: true,
            grid_spacing_m: 0.008,
            seal_candidates: 10,
            max_candidates: 160,
            angle_every: 0,
            angle_tilt_deg: 15.0,
        }
    }
}

/// A parameter outside its range.
#[derive(Debug, thiserror::Error)]
#[error("sim.{key} = {value}: {why}")]
pub struct SimConfigError {
    /// Key under `[sim]`.
    pub key: &'static str,
    /// The value as given.
    pub value: String,
    /// What is wrong.
    pub why: &'static str,
}

impl SimConfig {
    /// Parse the `[sim]` table of a TOML document (missing keys keep their defaults).
    pub fn from_toml_str(text: &str) -> Result<Self, String> {
        #[derive(Deserialize)]
        struct Doc {
            #[serde(default)]
            sim: SimConfig,
        }
        let doc: Doc = toml::from_str(text).map_err(|e| e.to_string())?;
        doc.sim.validate().map_err(|e| e.to_string())?;
        Ok(doc.sim)
    }

    /// Check every range.
    pub fn validate(&self) -> Result<(), SimConfigError> {
        fn positive(key: &'static str, v: f32) -> Result<(), SimConfigError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SimConfigError {
                    key,
                    value: v.to_string(),
                    why: "must be a finite number > 0",
                })
            }
        }
        positive("step_s", self.step_s)?;
        if self.step_s > 0.02 {
            return Err(SimConfigError {
                key: "step_s",
                value: self.step_s.to_string(),
                why: "steps above 20 ms let objects tunnel through 55 mm walls",
            });
        }
        positive("settle_max_s", self.settle_max_s)?;
        positive("stability_check_s", self.stability_check_s)?;
        positive("stability_max_shift_m", self.stability_max_shift_m)?;
        positive("rest_speed_m_s", self.rest_speed_m_s)?;
        positive("rest_angular_rad_s", self.rest_angular_rad_s)?;
        positive("move_threshold_m", self.move_threshold_m)?;
        positive("move_threshold_deg", self.move_threshold_deg)?;
        positive("approach_speed_m_s", self.approach_speed_m_s)?;
        positive("push_gain_n_s_per_m", self.push_gain_n_s_per_m)?;
        positive("ramp_n_per_s", self.ramp_n_per_s)?;
        positive("max_force_n", self.max_force_n)?;
        if !(self.cup_wall_allowance_m >= 0.0 && self.cup_wall_allowance_m < 0.01) {
            return Err(SimConfigError {
                key: "cup_wall_allowance_m",
                value: self.cup_wall_allowance_m.to_string(),
                why: "must be in [0, 0.01) metres",
            });
        }
        if !(0.0..=crate::world::WALL_M).contains(&self.wall_overhang_m) {
            return Err(SimConfigError {
                key: "wall_overhang_m",
                value: self.wall_overhang_m.to_string(),
                why: "must be in [0, 0.02] metres (at most the walls' thickness, world::WALL_M)",
            });
        }
        positive("horizon_s", self.horizon_s)?;
        positive("oscillation_drop_n", self.oscillation_drop_n)?;
        positive("grid_spacing_m", self.grid_spacing_m)?;
        for (key, [lo, hi]) in [("spawn_x_m", self.spawn_x_m), ("spawn_y_m", self.spawn_y_m)] {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi && lo.abs() < 3.0 && hi.abs() < 3.0) {
                return Err(SimConfigError {
                    key,
                    value: format!("[{lo}, {hi}]"),
                    why: "must be [low, high] with low <= high, |values| < 3 m",
                });
            }
        }
        if !(self.spawn_z_m >= 0.0 && self.spawn_z_m < 3.0) {
            return Err(SimConfigError {
                key: "spawn_z_m",
                value: self.spawn_z_m.to_string(),
                why: "must be in [0, 3) metres",
            });
        }
        if self.solver_iterations == 0 {
            return Err(SimConfigError {
                key: "solver_iterations",
                value: "0".into(),
                why: "must be >= 1",
            });
        }
        if self.rest_steps == 0 {
            return Err(SimConfigError {
                key: "rest_steps",
                value: "0".into(),
                why: "must be >= 1",
            });
        }
        if !(0.0..0.5).contains(&self.mass_jitter) {
            return Err(SimConfigError {
                key: "mass_jitter",
                value: self.mass_jitter.to_string(),
                why: "must be in [0, 0.5)",
            });
        }
        let [lo, hi] = self.friction_range;
        if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi) {
            return Err(SimConfigError {
                key: "friction_range",
                value: format!("[{lo}, {hi}]"),
                why: "must be [low, high] with 0 <= low <= high",
            });
        }
        for (key, v) in [
            (
                "controller_position_sigma_m",
                self.controller_position_sigma_m,
            ),
            (
                "controller_angle_sigma_deg",
                self.controller_angle_sigma_deg,
            ),
            ("bin_friction", self.bin_friction),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimConfigError {
                    key,
                    value: v.to_string(),
                    why: "must be a finite number >= 0",
                });
            }
        }
        if self.max_candidates == 0 {
            return Err(SimConfigError {
                key: "max_candidates",
                value: "0".into(),
                why: "must be >= 1",
            });
        }
        if !(self.angle_tilt_deg > 0.0 && self.angle_tilt_deg <= 45.0) {
            return Err(SimConfigError {
                key: "angle_tilt_deg",
                value: self.angle_tilt_deg.to_string(),
                why: "must be in (0, 45] degrees",
            });
        }
        Ok(())
    }

    /// Physics steps in the execution horizon.
    pub fn horizon_steps(&self) -> usize {
        (self.horizon_s / self.step_s).ceil() as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_values_name_the_key() {
        SimConfig::default().validate().unwrap();
        let e = SimConfig::from_toml_str("[sim]\npush_gain_n_s_per_m = -1.0\n").unwrap_err();
        assert!(e.contains("sim.push_gain_n_s_per_m = -1"), "{e}");
        let e = SimConfig::from_toml_str("[sim]\nspawn_x_m = [0.2, 0.1]\n").unwrap_err();
        assert!(e.contains("sim.spawn_x_m"), "{e}");
        let e = SimConfig::from_toml_str("[sim]\nwall_overhang_m = 0.05\n").unwrap_err();
        assert!(e.contains("sim.wall_overhang_m = 0.05"), "{e}");
        let e = SimConfig::from_toml_str("[sim]\nfriction_range = [0.8, 0.2]\n").unwrap_err();
        assert!(e.contains("sim.friction_range"), "{e}");
        let e = SimConfig::from_toml_str("[sim]\nno_such_key = 1\n").unwrap_err();
        assert!(e.contains("no_such_key"), "{e}");
        let c = SimConfig::from_toml_str("[sim]\nhorizon_s = 2.0\n").unwrap();
        assert_eq!(c.horizon_s, 2.0);
        assert_eq!(
            c.push_gain_n_s_per_m,
            SimConfig::default().push_gain_n_s_per_m
        );
    }
}
