//! What a thread that sleeps between frames loses, and what gets it back: tract runs the
//! shipped model on a real crop back to back, and after sleeping one camera interval with
//! nothing, spinning, touching other memory or one throwaway run in between, the cases taking
//! turns so the machine's drift falls on all alike (docs/deployment.md, "Wake-up").
//!
//! `cargo run --release -p dynamo-bench --example idle_penalty [ROUNDS]`

use dynamo_bench::infer::crop_tensor;
use dynamo_grasp::onnx::OnnxModel;
use dynamo_pipeline::frames::{boxed_zeroed, AffordanceMaps};
use dynamo_rt_config::Config;
use std::time::{Duration, Instant};

/// What happens between two timed runs.
#[derive(Clone, Copy)]
enum Between {
    Nothing,
    Sleep,
    SleepThenSpin,
    SleepThenTouch,
    SleepThenRun,
}

const CASES: [(Between, &str); 5] = [
    (Between::Nothing, "back to back"),
    (Between::Sleep, "after sleeping"),
    (Between::SleepThenSpin, "sleep, then spin 3 ms"),
    (Between::SleepThenTouch, "sleep, then touch 8 MiB"),
    (Between::SleepThenRun, "sleep, then one throwaway run"),
];

fn main() -> Result<(), String> {
    let rounds: usize = std::env::args()
        .nth(1)
        .map_or(Ok(60), |a| a.parse())
        .map_err(|e| format!("ROUNDS: {e}"))?
        .max(1);
    let cfg = Config::default();
    let interval = Duration::from_secs_f64(1.0 / cfg.pipeline.camera_rate_hz);
    let spin = Duration::from_millis(3);
    let path = std::path::Path::new("models/dynamo_grasp_fast.onnx");
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut model = OnnxModel::from_bytes(&bytes, path, 1).map_err(|e| e.to_string())?;
    let tensor = crop_tensor(&cfg);
    let mut out = boxed_zeroed::<AffordanceMaps>();
    let mut other_memory = vec![0u8; 8 << 20];
    let mut run =
        |model: &mut OnnxModel| model.run(&tensor, &mut out).map_err(|r| format!("{r:?}"));
    let mut times_ms: Vec<Vec<f64>> = vec![Vec::new(); CASES.len()];
    for round in 0..rounds + 3 {
        for (k, (between, _)) in CASES.iter().enumerate() {
            match between {
                Between::Nothing => run(&mut model)?,
                Between::Sleep => std::thread::sleep(interval),
                Between::SleepThenSpin => {
                    std::thread::sleep(interval - spin);
                    let start = Instant::now();
                    while start.elapsed() < spin {
                        std::hint::spin_loop();
                    }
                }
                Between::SleepThenTouch => {
                    std::thread::sleep(interval);
                    for byte in other_memory.iter_mut().step_by(64) {
                        *byte = byte.wrapping_add(1);
                    }
                }
                Between::SleepThenRun => {
                    std::thread::sleep(interval);
                    run(&mut model)?;
                }
            }
            let start = Instant::now();
            run(&mut model)?;
            if round >= 3 {
                times_ms[k].push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    println!("{:32} {:>8} {:>8}", "between runs", "p50_ms", "p90_ms");
    for ((_, name), t) in CASES.iter().zip(&mut times_ms) {
        t.sort_by(f64::total_cmp);
        println!(
            "{name:32} {:8.2} {:8.2}",
            t[t.len() / 2],
            t[t.len() * 9 / 10]
        );
    }
    Ok(())
}
