//! The movement penalty against the original DYNAMO-GRASP's own labels.
//!
//! The shared scenes 0 and 1 (`../shared/data/dynamo-grasp-samples/scene*`) record, per
//! executed grasp, the target's pose at every step of the original's 60 Hz loop from the
//! second pre-grasp on (`object_disp`: x, y, z, then a quaternion). The original's
//! preprocessing (`training/src/pre_processing_data_scripts/process_raw_files.py`) turned these
//! into the label maps its repository ships for the same two scenes
//! (`training/src/data/Processed_Data/{0,1}/0_label_{0,1}_1.npy`; the values are below, each
//! at its grasp's cell): `1 - m` with the thesis' movement sum `m` over every 5th pose, for a
//! success (scene 1) and for a push that timed out in contact (scene 0, its `penetration`).
//! Our movement sum and label rule (`dynamo_sim::grasp`), which label every simulated grasp,
//! must give the same numbers from the same tracks.

use dynamo_sim::grasp::{movement_of_track, success_label};

mod common;

/// The original's label at each grasp of a scene, in the order of its json files (read off
/// the shipped label maps at the cells the grasp pixels map to).
const ORIGINAL_LABELS: [(&str, [f64; 5]); 2] = [
    (
        "scene0",
        [
            0.991_831_138_972_877_9,
            0.999_954_483_273_861_4,
            0.999_949_733_036_469_6,
            0.999_967_531_048_121,
            0.999_965_464_169_154_2,
        ],
    ),
    (
        "scene1",
        [
            0.999_989_962_787_834_6,
            0.996_871_871_755_511_8,
            0.995_402_545_241_341_9,
            0.999_978_987_611_198_6,
            0.999_981_587_994_773_3,
        ],
    ),
];

/// The original's control and recording rate, Hz.
const ORIGINAL_LOOP_HZ: f32 = 60.0;

fn tracks(dir: &std::path::Path) -> Vec<(String, bool, Vec<[f32; 7]>)> {
    common::original_grasp_files(dir)
        .into_iter()
        .map(|f| {
            let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&f).unwrap())
                .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            let poses = v["object_disp"]
                .as_array()
                .unwrap_or_else(|| panic!("{}: no object_disp", f.display()))
                .iter()
                .map(|p| {
                    let p = p.as_array().unwrap();
                    assert_eq!(p.len(), 7, "{}: pose of 7 numbers", f.display());
                    std::array::from_fn(|i| p[i].as_f64().unwrap() as f32)
                })
                .collect();
            let name = f.file_name().unwrap().to_string_lossy().into_owned();
            (name, v["success"].as_bool().unwrap(), poses)
        })
        .collect()
}

#[test]
fn movement_and_label_rule_reproduce_the_originals_label_maps() {
    for (scene, labels) in ORIGINAL_LABELS {
        let dir = common::shared_dir()
            .join("data/dynamo-grasp-samples")
            .join(scene);
        assert!(dir.exists(), "sample data missing at {}", dir.display());
        let tracks = tracks(&dir);
        assert_eq!(tracks.len(), 5, "{scene}: five recorded grasps");
        for ((name, success, poses), original) in tracks.iter().zip(labels) {
            // Scene 1's grasps sealed; scene 0's timed out, which the original labelled the
            // same way (the thesis and our datasets label them 0).
            assert_eq!(*success, scene == "scene1", "{scene}/{name}");
            let m = movement_of_track(poses, ORIGINAL_LOOP_HZ);
            let ours = success_label(m) as f64;
            assert!(
                (ours - original).abs() < 2e-5,
                "{scene}/{name}: movement {m:.6} over {} poses gives {ours:.6}, the original {original:.6}",
                poses.len()
            );
        }
    }
}

#[test]
fn movement_sum_samples_at_12_hz_and_counts_turns_of_either_sign() {
    // A target sliding 1 mm per 60 Hz step for 61 poses: 12 samples apart by 5 mm.
    let identity = [0.0, 0.0, 0.0, 1.0];
    let slide: Vec<[f32; 7]> = (0..61)
        .map(|i| {
            let [a, b, c, d] = identity;
            [i as f32 * 0.001, 0.0, 0.0, a, b, c, d]
        })
        .collect();
    assert!((movement_of_track(&slide, 60.0) - 0.060).abs() < 1e-5);
    // The same quaternion with its sign flipped is no turn; a 90 deg turn about z costs
    // 1 - cos 45 deg.
    let flipped = [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
    ];
    assert!(movement_of_track(&flipped, 12.0).abs() < 1e-7);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    let turn = [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, h, h],
    ];
    assert!((movement_of_track(&turn, 12.0) - (1.0 - h)).abs() < 1e-6);
    // Above the clamp the original's rule scores a success 0.7, beyond 0.8 zero.
    assert!((success_label(0.5) - 0.7).abs() < 1e-6);
    assert_eq!(success_label(0.9), 0.0);
}
