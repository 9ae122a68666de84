//! The reach decision on the default cell (the original DYNAMO-GRASP pod bin): a reachable
//! grasp yields joints and a trajectory whose every sample respects the limits; the tool's
//! geometry decides what is refused and reports the link and wall; bad candidates yield a
//! status, never a panic.

use dynamo_contract::{DecisionStatus, GraspCandidate, GraspDecision};
use dynamo_geometry::collision::Wall;
use dynamo_geometry::kinematics::matrix_to_isometry;
use dynamo_grasp::planner::{ArmLink, ArmState, ReachPlanner};
use dynamo_rt_config::Config;
use nalgebra::{Point3, Vector3};

/// A candidate at base-frame point `p` approached along base direction `v`, expressed in the
/// camera frame of the observation pose.
fn candidate(planner: &ReachPlanner, cfg: &Config, p: [f64; 3], v: [f64; 3]) -> GraspCandidate {
    let cam = planner.camera_pose(&cfg.camera.observation_pose_rad);
    let pc = cam.inverse() * Point3::from(Vector3::from(p));
    let vc = (cam.rotation.inverse() * Vector3::from(v)).normalize();
    GraspCandidate {
        point_m: [pc.x as f32, pc.y as f32, pc.z as f32],
        approach: [vc.x as f32, vc.y as f32, vc.z as f32],
        score: 1.0,
        seal_score: 1.0,
        cluster_size: 10,
        ..Default::default()
    }
}

/// A bin-frame point (x into the bin, z up from the floor) in the base frame.
fn in_bin(cfg: &Config, p: [f64; 3]) -> [f64; 3] {
    let q = dynamo_geometry::cell::bin_pose(cfg) * Point3::from(Vector3::from(p));
    [q.x, q.y, q.z]
}

/// A bin-frame direction in the base frame.
fn dir_in_bin(cfg: &Config, v: [f64; 3]) -> [f64; 3] {
    let q = dynamo_geometry::cell::bin_pose(cfg).rotation * Vector3::from(v);
    [q.x, q.y, q.z]
}

fn plan(planner: &mut ReachPlanner, cfg: &Config, c: GraspCandidate) -> GraspDecision {
    let mut d = GraspDecision::default();
    let state = ArmState::at_rest(cfg.robot.home_pose_rad);
    planner.plan(&[c], &cfg.camera.observation_pose_rad, &state, &mut d);
    d
}

#[test]
fn reachable_grasp_has_joints_and_a_limit_respecting_trajectory() {
    let cfg = Config::default();
    let mut planner = ReachPlanner::new(&cfg);
    // An object face 5 cm in front of the bin's back wall, 8 cm up, pushed along the bin axis.
    let p = in_bin(&cfg, [0.10, 0.0, 0.08]);
    let v = dir_in_bin(&cfg, [1.0, 0.0, 0.0]);
    let c = candidate(&planner, &cfg, p, v);
    let d = plan(&mut planner, &cfg, c);
    assert_eq!(
        d.status,
        DecisionStatus::Grasp as u32,
        "status {}",
        d.status
    );
    assert!(d.trajectory_duration_s > 0.0);
    // The grasp joints put the TCP on p with its z axis along v.
    let kin = planner.kinematics();
    let flange = matrix_to_isometry(&kin.fk_matrix(&d.grasp_joints_rad));
    let tcp = flange * planner.flange_tcp();
    let err = (tcp.translation.vector - Vector3::from(p)).norm();
    assert!(err < 1e-3, "TCP {} m from p", err);
    let z = tcp.rotation * Vector3::z();
    assert!((z - Vector3::from(v)).norm() < 1e-6, "approach axis {z}");
    // Replay with ruckig's own sampling every 2 ms (one UR control cycle).
    let (q_min, q_max) = planner.limits();
    let (v_max, a_max, _) = planner.dynamic_limits();
    let samples = planner.trajectory_samples(0.002);
    assert!(samples.len() > 10);
    for (t, q, dq, ddq) in &samples {
        for j in 0..6 {
            assert!(
                q[j] >= q_min[j] - 1e-9 && q[j] <= q_max[j] + 1e-9,
                "t={t}: joint {j} at {}",
                q[j]
            );
            assert!(
                dq[j].abs() <= v_max[j] + 1e-6,
                "t={t}: joint {j} speed {}",
                dq[j]
            );
            assert!(
                ddq[j].abs() <= a_max[j] + 1e-6,
                "t={t}: joint {j} acceleration {}",
                ddq[j]
            );
        }
    }
    let (_, q_end, dq_end, _) = samples.last().unwrap();
    for j in 0..6 {
        assert!((q_end[j] - d.entry_joints_rad[j]).abs() < 1e-6);
        assert!(dq_end[j].abs() < 1e-6);
    }
}

#[test]
fn bad_candidates_give_a_status_not_a_panic() {
    let cfg = Config::default();
    let mut planner = ReachPlanner::new(&cfg);
    let ok = candidate(
        &planner,
        &cfg,
        in_bin(&cfg, [0.10, 0.0, 0.08]),
        dir_in_bin(&cfg, [1.0, 0.0, 0.0]),
    );
    let mut nan = ok;
    nan.approach = [f32::NAN, 0.0, 1.0];
    let mut zero = ok;
    zero.approach = [0.0; 3];
    let mut nan_p = ok;
    nan_p.point_m[1] = f32::NAN;
    for (what, c) in [
        ("NaN approach", nan),
        ("zero approach", zero),
        ("NaN point", nan_p),
    ] {
        let d = plan(&mut planner, &cfg, c);
        assert_eq!(d.status, DecisionStatus::Unreachable as u32, "{what}");
        assert!(d.grasp_joints_rad.iter().all(|q| q.is_finite()));
    }
    // Beyond reach: 3 m away.
    let far = candidate(&planner, &cfg, [3.0, 0.0, 0.3], [1.0, 0.0, 0.0]);
    assert_eq!(
        plan(&mut planner, &cfg, far).status,
        DecisionStatus::Unreachable as u32
    );
    // Inside the shoulder cylinder: right above the base, approached downward.
    let inside = candidate(&planner, &cfg, [0.0, 0.02, 0.5], [0.0, 0.0, -1.0]);
    assert_eq!(
        plan(&mut planner, &cfg, inside).status,
        DecisionStatus::Unreachable as u32
    );
    // Through the bin's side wall: approach from +y outside the bin.
    let wall = candidate(
        &planner,
        &cfg,
        in_bin(&cfg, [0.07, 0.19, 0.1]),
        dir_in_bin(&cfg, [0.0, -1.0, 0.0]),
    );
    let s = plan(&mut planner, &cfg, wall).status;
    assert_ne!(
        s,
        DecisionStatus::Grasp as u32,
        "an approach through the side wall must fail"
    );
    // No candidates at all.
    let mut d = GraspDecision::default();
    planner.plan(
        &[],
        &cfg.camera.observation_pose_rad,
        &ArmState::at_rest(cfg.robot.home_pose_rad),
        &mut d,
    );
    assert_eq!(d.status, DecisionStatus::NoCandidate as u32);
}

#[test]
fn the_epick_body_decides_how_low_the_cup_may_go() {
    let cfg = Config::default();
    let mut planner = ReachPlanner::new(&cfg);
    let state = ArmState::at_rest(cfg.robot.home_pose_rad);
    let cam = planner.camera_pose(&cfg.camera.observation_pose_rad);
    let v = dir_in_bin(&cfg, [1.0, 0.0, 0.0]);
    // Near the opening the fat body stays outside the pod: a point 25 mm above the floor,
    // 3 cm in, is reachable (the slim rod and the cup are inside, 20 mm cup radius clear).
    let near = candidate(&planner, &cfg, in_bin(&cfg, [0.03, 0.0, 0.025]), v);
    assert!(planner.try_candidate(&near, &cam, &state).is_ok());
    // 12 cm in, the body (radius 38.5 mm, from 73 mm behind the cup face) is inside the bin
    // and 25 mm is too low for it: the floor, reported as the body's.
    let deep = candidate(&planner, &cfg, in_bin(&cfg, [0.12, 0.0, 0.025]), v);
    assert_eq!(
        planner.try_candidate(&deep, &cam, &state).unwrap_err(),
        DecisionStatus::Collision
    );
    let c = planner.last_contact().expect("a contact is reported");
    assert_eq!((c.link, c.wall), (ArmLink::ToolBody, Wall::Floor));
    // 5 cm up the body clears the floor at that depth too.
    let higher = candidate(&planner, &cfg, in_bin(&cfg, [0.12, 0.0, 0.05]), v);
    assert!(planner.try_candidate(&higher, &cam, &state).is_ok());
}

#[test]
fn moving_arm_state_is_a_valid_trajectory_start() {
    let cfg = Config::default();
    let mut planner = ReachPlanner::new(&cfg);
    let mut state = ArmState::at_rest(cfg.robot.home_pose_rad);
    state.dq = [0.2, -0.1, 0.1, 0.0, 0.05, 0.0];
    let target = cfg.robot.home_pose_rad.map(|q| q + 0.2);
    let d = planner.trajectory_to(&state, &target).expect("trajectory");
    assert!(d > 0.0);
    // A start faster than the limits is refused, not passed to ruckig.
    state.dq[0] = 100.0;
    assert!(planner.trajectory_to(&state, &target).is_err());
}

#[test]
fn a_measured_start_acceleration_beyond_the_limit_is_clamped_and_counted() {
    let cfg = Config::default();
    let mut planner = ReachPlanner::new(&cfg);
    let mut state = ArmState::at_rest(cfg.robot.home_pose_rad);
    state.dq = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0];
    // A finite-difference spike: far beyond what the arm can do.
    state.ddq = [500.0, 0.0, 0.0, 0.0, 0.0, -500.0];
    let target = cfg.robot.home_pose_rad.map(|q| q + 0.2);
    assert!(planner.trajectory_to(&state, &target).is_ok());
    assert_eq!(planner.counts.clamped_start_accelerations, 2);
    // Not a number is still refused.
    state.ddq[1] = f64::NAN;
    assert!(planner.trajectory_to(&state, &target).is_err());
}

/// Candidates spread over the bin: points anywhere inside it, approaches up to 70 degrees off
/// the bin axis in every direction, so that some are planned, some hit with the tool and
/// some with the arm.
fn spread_candidates(planner: &ReachPlanner, cfg: &Config, n: usize) -> Vec<GraspCandidate> {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20261225);
    let [depth, width, height] = cfg.cell.bin_size_m;
    (0..n)
        .map(|_| {
            let p = [
                rng.random_range(0.0..depth),
                rng.random_range(-0.5 * width..0.5 * width),
                rng.random_range(0.0..height),
            ];
            let tilt = rng.random_range(0.0f64..70.0).to_radians();
            let azimuth = rng.random_range(0.0..std::f64::consts::TAU);
            let v = [
                tilt.cos(),
                tilt.sin() * azimuth.cos(),
                tilt.sin() * azimuth.sin(),
            ];
            candidate(planner, cfg, in_bin(cfg, p), dir_in_bin(cfg, v))
        })
        .collect()
}

#[test]
fn checking_the_tool_once_per_candidate_decides_as_checking_every_roll() {
    let cfg = Config::default();
    let mut pruned = ReachPlanner::new(&cfg);
    let mut every_roll = ReachPlanner::new(&cfg);
    every_roll.set_roll_pruning(false);
    let cam = pruned.camera_pose(&cfg.camera.observation_pose_rad);
    let state = ArmState::at_rest(cfg.robot.home_pose_rad);
    let (mut planned, mut tool_hits, mut arm_hits) = (0, 0, 0);
    for (i, c) in spread_candidates(&pruned, &cfg, 1000).iter().enumerate() {
        let a = pruned.try_candidate(c, &cam, &state);
        let b = every_roll.try_candidate(c, &cam, &state);
        match (&a, &b) {
            (Ok(pa), Ok(pb)) => {
                assert_eq!(pa.grasp, pb.grasp, "candidate {i}: grasp joints");
                assert_eq!(pa.entry, pb.entry, "candidate {i}: entry joints");
                assert_eq!(pa.duration_s, pb.duration_s, "candidate {i}: duration");
                planned += 1;
            }
            (Err(sa), Err(sb)) => assert_eq!(sa, sb, "candidate {i}: status"),
            _ => panic!("candidate {i}: pruned {a:?}, every roll {b:?}"),
        }
        assert_eq!(
            pruned.last_contact(),
            every_roll.last_contact(),
            "candidate {i}: contact"
        );
        assert_eq!(
            pruned.last_phase(),
            every_roll.last_phase(),
            "candidate {i}: phase"
        );
        assert_eq!(
            pruned.last_joints(),
            every_roll.last_joints(),
            "candidate {i}: joints"
        );
        match pruned.last_contact().map(|c| c.link) {
            Some(ArmLink::Cup | ArmLink::ToolRod | ArmLink::ToolBody) => tool_hits += 1,
            Some(_) => arm_hits += 1,
            None => {}
        }
    }
    // The sample exercises each way a candidate ends.
    assert!(planned >= 100, "{planned} planned");
    assert!(tool_hits >= 200, "{tool_hits} tool-chain collisions");
    assert!(arm_hits >= 5, "{arm_hits} arm-link collisions");
    println!("{planned} planned, {tool_hits} tool and {arm_hits} arm collisions of 1000");
}
