//! Every simulator parameter in one documented place (`[sim]` tables in TOML).
//!
//! Defaults follow the thesis (chapter 3.5) and the original simulator where they state a
//! number; where they do not, the value is ours and the comment says why it was chosen.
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
    /// Longest settling, seconds; a scene still moving after this is rejected.
    pub settle_max_s: f32,
    /// Objects are dropped from this height above their placed pose, metres.
    pub drop_height_m: f32,
    /// A scene whose object moved more than this while settling is rejected (it fell over
    /// or slid off its support: the generator's placement was not a stable one), metres.
    pub settle_max_shift_m: f32,
    /// At rest: every object slower than this, metres per second ...
    pub rest_speed_m_s: f32,
    /// ... and turning slower than this, radians per second.
    pub rest_angular_rad_s: f32,
    /// Consecutive steps at rest that end settling; also the window over which the target's
    /// motion is judged during a grasp.
    pub rest_steps: usize,
    /// During a grasp the target "moves" when it travelled more than this over the last
    /// `rest_steps` steps, metres (the original's test was 0.3 mm per step); contact jitter
    /// under a rising force stays below it.
    pub move_threshold_m: f32,
    /// ... or turned more than this over the window, degrees.
    pub move_threshold_deg: f32,
    /// Constant push while the target moves, newtons (thesis: f_c). 3 N tips a 120 mm
    /// cylinder pushed near its top and slides a box, but does not tip one pushed low.
    pub push_force_n: f32,
    /// Force ramp once the target is supported, newtons per second.
    pub ramp_n_per_s: f32,
    /// Largest execution time from first contact, seconds (timeout = failure).
    pub horizon_s: f32,
    /// Tilt of the target's initially vertical axis that counts as toppled, degrees.
    pub topple_deg: f32,
    /// Where the approach starts: this far before the grasp point along v, metres.
    pub approach_start_m: f32,
    /// Cup radius for the approach sweep and the rim, metres (EPick 40 mm cup).
    pub cup_radius_m: f32,
    /// Cup height, metres (normalises S_deform).
    pub cup_height_m: f32,
    /// Tool (cup + shaft) length swept along the approach for collisions, metres.
    pub tool_length_m: f32,
    /// Mass randomisation, +- fraction (thesis: 5 / 10 %).
    pub mass_jitter: f32,
    /// Friction coefficient range of objects (the bin is `bin_friction`).
    pub friction_range: [f32; 2],
    /// Bin surface friction.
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
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            step_s: 1.0 / 240.0,
            solver_iterations: 8,
            settle_max_s: 2.0,
            drop_height_m: 0.002,
            settle_max_shift_m: 0.03,
            rest_speed_m_s: 0.005,
            rest_angular_rad_s: 0.05,
            rest_steps: 6,
            move_threshold_m: 0.001,
            move_threshold_deg: 1.0,
            push_force_n: 3.0,
            ramp_n_per_s: 30.0,
            horizon_s: 3.0,
            topple_deg: 25.0,
            approach_start_m: 0.10,
            cup_radius_m: 0.02,
            cup_height_m: 0.023,
            tool_length_m: 0.08,
            mass_jitter: 0.10,
            friction_range: [0.3, 0.7],
            bin_friction: 0.5,
            controller_position_sigma_m: 0.0015,
            controller_angle_sigma_deg: 2.0,
            seal_force_noise: true,
            grid_spacing_m: 0.008,
            seal_candidates: 10,
            max_candidates: 160,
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
        positive("settle_max_shift_m", self.settle_max_shift_m)?;
        positive("rest_speed_m_s", self.rest_speed_m_s)?;
        positive("rest_angular_rad_s", self.rest_angular_rad_s)?;
        positive("move_threshold_m", self.move_threshold_m)?;
        positive("move_threshold_deg", self.move_threshold_deg)?;
        positive("push_force_n", self.push_force_n)?;
        positive("ramp_n_per_s", self.ramp_n_per_s)?;
        positive("horizon_s", self.horizon_s)?;
        positive("topple_deg", self.topple_deg)?;
        positive("approach_start_m", self.approach_start_m)?;
        positive("cup_radius_m", self.cup_radius_m)?;
        positive("cup_height_m", self.cup_height_m)?;
        positive("tool_length_m", self.tool_length_m)?;
        positive("grid_spacing_m", self.grid_spacing_m)?;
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
        if !(self.drop_height_m >= 0.0 && self.drop_height_m < 0.1) {
            return Err(SimConfigError {
                key: "drop_height_m",
                value: self.drop_height_m.to_string(),
                why: "must be in [0, 0.1)",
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
        let e = SimConfig::from_toml_str("[sim]\npush_force_n = -1.0\n").unwrap_err();
        assert!(e.contains("sim.push_force_n = -1"), "{e}");
        let e = SimConfig::from_toml_str("[sim]\nfriction_range = [0.8, 0.2]\n").unwrap_err();
        assert!(e.contains("sim.friction_range"), "{e}");
        let e = SimConfig::from_toml_str("[sim]\nno_such_key = 1\n").unwrap_err();
        assert!(e.contains("no_such_key"), "{e}");
        let c = SimConfig::from_toml_str("[sim]\nhorizon_s = 2.0\n").unwrap();
        assert_eq!(c.horizon_s, 2.0);
        assert_eq!(c.push_force_n, SimConfig::default().push_force_n);
    }
}
