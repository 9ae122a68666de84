//! `dynamo doctor`: what this machine grants the configured pipeline (RT priority, memory
//! locking, CPUs and their isolation, shared memory) and what is missing.

use crate::cli::{load_config, ConfigArgs};
use anyhow::Result;
use clap::Args;
use dynamo_pipeline::frames::*;
use serde::Serialize;
use std::process::ExitCode;

/// `dynamo doctor`
#[derive(Args)]
pub struct DoctorArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// JSON output.
    #[arg(long)]
    json: bool,
}

/// One finding.
#[derive(Debug, Serialize)]
pub struct Check {
    /// What was checked.
    pub what: String,
    /// What the machine has.
    pub found: String,
    /// "ok", "warn" (works, not real-time grade) or "missing" (the configuration needs it).
    pub status: &'static str,
    /// How to fix it.
    pub hint: String,
}

fn read(path: &str) -> String {
    std::fs::read_to_string(path)
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

fn rlimit(resource: libc::__rlimit_resource_t) -> (u64, u64) {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes into the struct we own.
    unsafe { libc::getrlimit(resource, &mut r) };
    (r.rlim_cur, r.rlim_max)
}

fn fmt_limit(v: u64) -> String {
    if v == libc::RLIM_INFINITY {
        "unlimited".into()
    } else {
        v.to_string()
    }
}

/// Can this process give a thread SCHED_FIFO at `prio`? Tried on a scratch thread.
fn fifo_allowed(prio: u8) -> bool {
    std::thread::spawn(move || dynamo_pipeline::rt::set_fifo_priority(prio).is_ok())
        .join()
        .unwrap_or(false)
}

/// Shared memory the pipeline's services reserve, bytes (per publisher: every subscriber slot
/// holds buffer + borrowed samples, plus the publisher's loans): every output edge of the
/// graph, plus the robot-state side input.
fn shm_needed(cfg: &dynamo_rt_config::Config) -> u64 {
    use dynamo_pipeline::transport::{camera_capacity, EdgePayload, EdgeQos};
    let camera = camera_capacity(cfg);
    let bytes = |q: EdgeQos, size: usize| {
        let samples = q.max_subscribers * (q.subscriber_buffer + q.subscriber_borrowed) + 2;
        (samples * (size + std::mem::size_of::<FrameHeader>() + 64)) as u64
    };
    let graph = dynamo_launcher::graph::pipeline_graph();
    let edges: u64 = graph
        .decls()
        .map(|d| bytes(d.output_qos, (d.output_bytes)(&camera)))
        .sum();
    edges + bytes(RobotState::QOS, std::mem::size_of::<RobotState>())
}

/// The cores' idle states against `pipeline.cpu_latency_us` (docs/deployment.md, "Idle
/// states"): which cpuidle driver decides them, the PM QoS target in force, and whether the
/// request the configuration asks for can be made.
fn idle_states_check(cfg: &dynamo_rt_config::Config, needs_rt: bool) -> Check {
    use dynamo_pipeline::rt::{cpu_latency_in_force_us, cpuidle_driver, CPU_LATENCY_DEVICE};
    let driver = cpuidle_driver();
    let in_force = match cpu_latency_in_force_us() {
        Ok(us) if us >= 2_000_000_000 => "no request in force".to_string(),
        Ok(us) => format!("{us} us in force"),
        Err(e) => e,
    };
    let device = std::ffi::CString::new(CPU_LATENCY_DEVICE).expect("no NUL in the path");
    // SAFETY: access reads the NUL-terminated path we own.
    let writable = unsafe { libc::access(device.as_ptr(), libc::W_OK) } == 0;
    let asked = cfg.pipeline.cpu_latency_us;
    let found = format!(
        "cpuidle driver {}; PM QoS {in_force}; cpu_latency_us = {}; {CPU_LATENCY_DEVICE} {}",
        driver.as_deref().unwrap_or("none (idle is the CPU's halt)"),
        asked.map_or("unset".to_string(), |us| us.to_string()),
        if writable { "writable" } else { "not writable" },
    );
    let status = match (asked, writable, &driver) {
        (Some(_), false, _) if needs_rt => "missing",
        (Some(_), false, _) => "warn",
        (None, _, Some(_)) => "warn",
        _ => "ok",
    };
    Check {
        what: "idle states (pipeline.cpu_latency_us)".into(),
        found,
        status,
        hint: format!(
            "pipeline.cpu_latency_us = 0 keeps the cores in their shallowest idle state while the \
             pipeline runs; it needs write access to {CPU_LATENCY_DEVICE} (root, or a udev rule)"
        ),
    }
}

/// Whether the learned models' convolutions run by dynamo's direct kernels here
/// (`infer.direct_convolutions`, docs/performance.md, "Direct convolutions"): they need x86-64
/// with AVX2 and FMA; elsewhere tract's own plan runs, slower.
fn convolution_kernels_check(cfg: &dynamo_rt_config::Config) -> Check {
    let cpu = dynamo_grasp::direct_conv::cpu_supported();
    let (asked, winograd) = (cfg.infer.direct_convolutions, cfg.infer.winograd);
    let wide = dynamo_grasp::direct_conv::Lanes::detect(cfg.infer.avx512)
        == dynamo_grasp::direct_conv::Lanes::Avx512;
    let mut runs = match (cpu && asked, winograd) {
        (true, true) => "direct kernels, Winograd F(2x2, 3x3) for the 3x3".to_string(),
        (true, false) => "direct kernels".to_string(),
        (false, _) => "tract's im2col and matmul".to_string(),
    };
    if cpu && asked {
        runs += if wide {
            ", products in AVX-512 registers"
        } else {
            ", products in AVX2 registers"
        };
    }
    Check {
        what: "inference convolutions (infer.direct_convolutions, infer.winograd, infer.avx512)"
            .into(),
        found: format!(
            "CPU {}; direct_convolutions = {asked}, winograd = {winograd}, avx512 = {}: {runs}",
            match (cpu, dynamo_grasp::direct_conv::Lanes::detect(true)) {
                (true, dynamo_grasp::direct_conv::Lanes::Avx512) => "has AVX2, FMA and AVX-512F",
                (true, _) => "has AVX2 and FMA",
                (false, _) => "lacks AVX2 or FMA (or is not x86-64)",
            },
            cfg.infer.avx512,
        ),
        status: if cpu && asked { "ok" } else { "warn" },
        hint: "on x86-64 with AVX2 and FMA, infer.direct_convolutions = true and infer.winograd = \
               true (the defaults) run the shipped model 1.7-1.8x faster than tract's plan"
            .into(),
    }
}

/// `dynamo doctor`: each check of the machine against the configuration, and the exit code.
pub fn doctor(a: DoctorArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let mut checks = Vec::new();
    let needs_rt = cfg.pipeline.require_rt;
    let want_prio = cfg.stages.max_priority();
    let (rt_cur, rt_max) = rlimit(libc::RLIMIT_RTPRIO);
    let fifo = fifo_allowed(want_prio.max(1));
    checks.push(Check {
        what: format!(
            "SCHED_FIFO priority {} (highest configured: {want_prio})",
            want_prio.max(1)
        ),
        found: format!(
            "{} (RLIMIT_RTPRIO {}/{}, euid {})",
            if fifo { "allowed" } else { "not allowed" },
            fmt_limit(rt_cur),
            fmt_limit(rt_max),
            unsafe { libc::geteuid() }
        ),
        status: if fifo {
            "ok"
        } else if want_prio > 0 && needs_rt {
            "missing"
        } else {
            "warn"
        },
        hint: "systemd: LimitRTPRIO=95 (tools/deploy/dynamo-rt.service), or CAP_SYS_NICE".into(),
    });
    let (ml_cur, ml_max) = rlimit(libc::RLIMIT_MEMLOCK);
    let ml_ok =
        ml_cur == libc::RLIM_INFINITY || ml_cur > 512 << 20 || unsafe { libc::geteuid() } == 0;
    checks.push(Check {
        what: "memory locking (mlockall)".into(),
        found: format!("RLIMIT_MEMLOCK {}/{}", fmt_limit(ml_cur), fmt_limit(ml_max)),
        status: if ml_ok {
            "ok"
        } else if cfg.pipeline.mlockall && needs_rt {
            "missing"
        } else {
            "warn"
        },
        hint: "systemd: LimitMEMLOCK=infinity, and pipeline.mlockall = true".into(),
    });
    let glibc = cfg!(all(target_os = "linux", target_env = "gnu"));
    checks.push(Check {
        what: "malloc keeps freed memory (pipeline.retain_freed_memory)".into(),
        found: format!(
            "{}; retain_freed_memory = {}",
            if glibc {
                "glibc malloc (mallopt)"
            } else {
                "not glibc: no mallopt"
            },
            cfg.pipeline.retain_freed_memory
        ),
        status: if glibc && cfg.pipeline.retain_freed_memory {
            "ok"
        } else if cfg.pipeline.retain_freed_memory && needs_rt {
            "missing"
        } else {
            "warn"
        },
        hint: "pipeline.retain_freed_memory = true (the default), on a glibc build: else freed \
               buffers fault in again on every frame"
            .into(),
    });
    let populate = dynamo_pipeline::rt::can_populate_shared_memory();
    checks.push(Check {
        what: "shared memory mapped up front (pipeline.populate_shared_memory)".into(),
        found: format!(
            "{}; populate_shared_memory = {}",
            match &populate {
                Ok(()) => "madvise(MADV_POPULATE_WRITE) works".to_string(),
                Err(e) => e.to_string(),
            },
            cfg.pipeline.populate_shared_memory
        ),
        status: if populate.is_ok() && cfg.pipeline.populate_shared_memory {
            "ok"
        } else {
            "warn"
        },
        hint:
            "Linux 5.14+ and pipeline.populate_shared_memory = true (the default): else a sample \
               slot first used late faults its pages on the hot path (or use mlockall)"
                .into(),
    });
    let cpus = dynamo_rt_config::available_cpus();
    let pinned: Vec<String> = cfg
        .stages
        .iter()
        .filter_map(|(n, s)| s.core.map(|c| format!("{n}->{c}")))
        .collect();
    checks.push(Check {
        what: "CPUs".into(),
        found: format!("{cpus} available (online {}); pinned stages: {}", read("/sys/devices/system/cpu/online"), if pinned.is_empty() { "none".to_string() } else { pinned.join(", ") }),
        status: if cpus >= 4 { "ok" } else { "warn" },
        hint: "one core per hot stage plus one for the OS is the real-time layout (5 stages: 6+ cores)".into(),
    });
    let isolated = read("/sys/devices/system/cpu/isolated");
    let nohz = read("/sys/devices/system/cpu/nohz_full");
    let cmdline = read("/proc/cmdline");
    let rcu = cmdline
        .split_whitespace()
        .find(|w| w.starts_with("rcu_nocbs="))
        .unwrap_or("")
        .to_string();
    checks.push(Check {
        what: "CPU isolation (isolcpus, nohz_full, rcu_nocbs)".into(),
        found: format!(
            "isolated [{}], nohz_full [{}], {}",
            isolated,
            nohz,
            if rcu.is_empty() {
                "no rcu_nocbs".to_string()
            } else {
                rcu
            }
        ),
        status: if isolated.is_empty() { "warn" } else { "ok" },
        hint: "kernel command line: isolcpus=2-6 nohz_full=2-6 rcu_nocbs=2-6 (docs/deployment.md)"
            .into(),
    });
    let rt_runtime = read("/proc/sys/kernel/sched_rt_runtime_us");
    checks.push(Check {
        what: "RT throttling (sched_rt_runtime_us)".into(),
        found: if rt_runtime.is_empty() {
            "unknown".into()
        } else {
            rt_runtime.clone()
        },
        status: if rt_runtime == "-1" || rt_runtime.is_empty() {
            "ok"
        } else {
            "warn"
        },
        hint:
            "busy-polling SCHED_FIFO stages are throttled to 95 % unless sched_rt_runtime_us = -1"
                .into(),
    });
    checks.push(idle_states_check(&cfg, needs_rt));
    checks.push(convolution_kernels_check(&cfg));
    let need = shm_needed(&cfg);
    // SAFETY: statvfs writes into the struct we own; the path is a valid C string.
    let (shm_free, shm_total) = unsafe {
        let mut s: libc::statvfs = std::mem::zeroed();
        if libc::statvfs(c"/dev/shm".as_ptr(), &mut s) == 0 {
            (s.f_bavail * s.f_frsize, s.f_blocks * s.f_frsize)
        } else {
            (0, 0)
        }
    };
    checks.push(Check {
        what: "/dev/shm".into(),
        found: format!(
            "{} MiB free of {} MiB; the pipeline reserves about {} MiB",
            shm_free >> 20,
            shm_total >> 20,
            need >> 20
        ),
        status: if shm_free > need { "ok" } else { "missing" },
        hint: "mount /dev/shm larger (tmpfs size=) or lower subscriber counts".into(),
    });
    let failing = checks.iter().any(|c| c.status == "missing");
    if a.json {
        println!("{}", serde_json::to_string_pretty(&checks)?);
    } else {
        for c in &checks {
            println!("[{:<7}] {}: {}", c.status, c.what, c.found);
            if c.status != "ok" {
                println!("          fix: {}", c.hint);
            }
        }
        println!(
            "{}",
            if failing {
                "doctor: the configured pipeline needs something this machine does not grant"
            } else {
                "doctor: the configured pipeline can start here (warnings: not real-time grade)"
            }
        );
    }
    Ok(if failing {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
