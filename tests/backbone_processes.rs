//! The stages as separate processes over the same services: a stage killed with SIGKILL
//! mid-run is restarted and the pipeline resumes; after shutdown no iceoryx2 files of the run
//! remain.

mod common;

use common::*;
use dynamo_pipeline::frames::GraspDecision;
use std::time::{Duration, Instant};

/// Receive decisions until `n` more arrived (bounded); returns their sequence numbers.
fn collect_decisions(
    sub: &dynamo_pipeline::transport::EdgeSubscriber<GraspDecision>,
    n: usize,
    limit: Duration,
    what: &str,
) -> Vec<u64> {
    let start = Instant::now();
    let mut seqs = Vec::new();
    while seqs.len() < n {
        assert!(
            start.elapsed() < limit,
            "{what}: only {} of {n} decisions within {limit:?}",
            seqs.len()
        );
        sub.wait(Duration::from_millis(50));
        while let Some(s) = sub.next().expect("receive") {
            seqs.push(s.user_header().sequence);
        }
    }
    seqs
}

fn stage(iso: &Isolation, name: &str) -> Guard {
    let mut args = vec!["stage".to_string(), name.to_string()];
    args.extend(iso.args());
    args.extend(quick_scene_args());
    args.extend([
        "--set".to_string(),
        "pipeline.camera_rate_hz=30".to_string(),
    ]);
    Guard::new(spawn(&args))
}

#[test]
fn killed_stage_restarts_and_the_pipeline_resumes_then_cleans_up() {
    let iso = Isolation::new("kill");
    {
        let transport = iso.transport();
        let node = transport.node("test_monitor").expect("node");
        let decisions = transport
            .subscriber::<GraspDecision>(&node)
            .expect("decision subscriber");

        let mut reach = stage(&iso, "reach");
        let mut cluster = stage(&iso, "cluster");
        let mut infer = stage(&iso, "infer");
        let mut crop = stage(&iso, "crop");
        let mut capture = stage(&iso, "capture");

        let before = collect_decisions(&decisions, 10, Duration::from_secs(60), "before the kill");
        let last_before = *before.iter().max().unwrap();

        // SIGKILL the crop process: no cleanup code runs in it.
        crop.child().kill().expect("kill crop");
        crop.child().wait().expect("reap crop");
        let mut crop2 = stage(&iso, "crop");

        let after = collect_decisions(&decisions, 10, Duration::from_secs(60), "after the restart");
        let resumed: Vec<u64> = after.iter().copied().filter(|&s| s > last_before).collect();
        assert!(
            resumed.len() >= 5,
            "decisions after restart should continue past sequence {last_before}: {after:?}"
        );

        // Orderly shutdown of everything that is left.
        for g in [
            &mut capture,
            &mut crop2,
            &mut infer,
            &mut cluster,
            &mut reach,
        ] {
            signal(g.child(), libc::SIGTERM);
        }
        for (g, name) in [
            (&mut capture, "capture"),
            (&mut crop2, "crop"),
            (&mut infer, "infer"),
            (&mut cluster, "cluster"),
            (&mut reach, "reach"),
        ] {
            let st = wait_exit(g.child(), Duration::from_secs(10), name);
            assert!(st.success(), "{name} exited with {st}");
        }
        drop(decisions);
        drop(node);
    }
    iso.assert_clean();
}
