//! Helpers shared by the integration tests: unique service names per test, spawning the
//! `dynamo` binary, bounded waits, and the iceoryx2 cleanup check.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

static COUNTER: AtomicU32 = AtomicU32::new(0);
static REMOVE_SEGMENTS_AT_EXIT: std::sync::Once = std::sync::Once::new();

/// At the test process's exit: remove every global management segment its isolations
/// created. A test that ends without [`Isolation::assert_clean`] (an early return, a run
/// refused before it started, a panic) would otherwise leave one 16-byte file in /dev/shm per
/// run of the suite.
extern "C" fn remove_this_process_global_segments() {
    dynamo_pipeline::transport::remove_global_segments(&format!("iox2_dt{}x", std::process::id()));
}

/// Service prefix and iceoryx2 file prefix unique to one test in one test process, so
/// parallel tests and parallel test runs never share a service.
#[derive(Debug, Clone)]
pub struct Isolation {
    /// Service-name prefix (`dynamo_test/<pid>_<n>/`).
    pub prefix: String,
    /// iceoryx2 file prefix (`iox2_dt<pid>x<n>_`).
    pub file_prefix: String,
}

impl Isolation {
    /// A fresh pair for `test`.
    pub fn new(test: &str) -> Self {
        REMOVE_SEGMENTS_AT_EXIT.call_once(|| {
            // SAFETY: registers a plain extern "C" function without arguments; the C library
            // calls it once, from exit(), which the test harness calls when it is done.
            unsafe { libc::atexit(remove_this_process_global_segments) };
        });
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        Self {
            prefix: format!("dynamo_test/{test}_{pid}_{n}/"),
            file_prefix: format!("iox2_dt{pid}x{n}_"),
        }
    }

    /// `--set` arguments selecting these names.
    pub fn args(&self) -> Vec<String> {
        vec![
            "--set".into(),
            format!("pipeline.prefix=\"{}\"", self.prefix),
            "--set".into(),
            format!("pipeline.iceoryx2_file_prefix=\"{}\"", self.file_prefix),
        ]
    }

    /// `args` followed by [`Isolation::args`]: a dynamo command line in this isolation.
    pub fn with(&self, args: &[&str]) -> Vec<String> {
        let mut v: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        v.extend(self.args());
        v
    }

    /// A transport for the test's own ports.
    pub fn transport(&self) -> dynamo_pipeline::transport::Transport {
        dynamo_pipeline::transport::Transport::new(&self.prefix, &self.file_prefix)
            .expect("transport")
    }

    /// iceoryx2 files of this test still present in /dev/shm and /tmp/iceoryx2, except the
    /// 16-byte global management segment (a node counter iceoryx2 keeps by design).
    pub fn leftover_files(&self) -> Vec<PathBuf> {
        let mut out = Vec::new();
        for dir in [
            "/dev/shm",
            "/tmp/iceoryx2",
            "/tmp/iceoryx2/nodes",
            "/tmp/iceoryx2/services",
        ] {
            if let Ok(rd) = std::fs::read_dir(dir) {
                for e in rd.flatten() {
                    let name = e.file_name().to_string_lossy().into_owned();
                    if name.starts_with(&self.file_prefix) && !name.ends_with(".global_mgmt") {
                        out.push(e.path());
                    }
                }
            }
        }
        out
    }

    /// Assert that no iceoryx2 file of this test is left, then remove the global segment.
    pub fn assert_clean(&self) {
        let left = self.leftover_files();
        self.remove_global_segment();
        assert!(left.is_empty(), "iceoryx2 files left behind: {left:?}");
    }

    /// Remove the global management segment this test's prefix created.
    pub fn remove_global_segment(&self) {
        dynamo_pipeline::transport::remove_global_segments(&self.file_prefix);
    }
}

/// The dynamo binary under test.
pub fn dynamo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dynamo"))
}

/// Run dynamo to completion, assert it succeeded, and parse its stdout as JSON.
pub fn run_json(args: &[String]) -> serde_json::Value {
    run_json_env(args, &[])
}

/// [`run_json`] with extra environment variables (e.g. PYTHONPATH for a Python child).
pub fn run_json_env(args: &[String], env: &[(&str, &std::ffi::OsStr)]) -> serde_json::Value {
    let out = dynamo()
        .args(args)
        .envs(env.iter().copied())
        .output()
        .expect("run dynamo");
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{args:?}: {e}: {}", String::from_utf8_lossy(&out.stdout)))
}

/// Spawn dynamo with arguments, stdout and stderr piped.
pub fn spawn(args: &[String]) -> Child {
    dynamo()
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn dynamo")
}

/// Send a signal to a child we started.
pub fn signal(child: &Child, sig: i32) {
    // SAFETY: plain kill(2) on the pid of a child this test spawned.
    unsafe {
        libc::kill(child.id() as i32, sig);
    }
}

/// Wait for a child to exit, at most `limit`; kill it and panic if it does not.
pub fn wait_exit(child: &mut Child, limit: Duration, what: &str) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(st) = child.try_wait().expect("try_wait") {
            return st;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Collect a finished child's stdout and stderr.
pub fn output(child: Child) -> (String, String) {
    let out = child.wait_with_output().expect("output");
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Kill a child on drop, so a failing test leaves no process behind.
pub struct Guard(pub Option<Child>);

impl Guard {
    /// Wrap.
    pub fn new(c: Child) -> Self {
        Self(Some(c))
    }
    /// The child.
    pub fn child(&mut self) -> &mut Child {
        self.0.as_mut().expect("child present")
    }
    /// Take it out (the test handles its exit).
    pub fn take(&mut self) -> Child {
        self.0.take().expect("child present")
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The shared data folder: `DYNAMO_SHARED_DIR`, else `shared/` beside the checkout (where CI
/// puts it).
pub fn shared_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("DYNAMO_SHARED_DIR") {
        return PathBuf::from(d);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared")
}

/// The original simulator's recorded grasps in a shared scene folder
/// (`data/dynamo-grasp-samples/scene*/json_data_*.json`), sorted by name.
pub fn original_grasp_files(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("json_data_")
        })
        .collect();
    files.sort();
    files
}

/// Settings that keep debug-build tests quick: few, small pre-rendered scenes.
pub fn quick_scene_args() -> Vec<String> {
    vec!["--set".into(), "camera.scene_count=2".into()]
}

/// A fresh directory under the system's temporary directory, `dynamo_<group>_<pid>_<name>`,
/// removed with everything in it when dropped (tests leave nothing behind).
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(group: &str, name: &str) -> Self {
        let d = std::env::temp_dir().join(format!("dynamo_{group}_{}_{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }
}

impl std::ops::Deref for TempDir {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::path::Path> for TempDir {
    fn as_ref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Meta data of a small test recording frame: `w` x `h` pixels, fx = fy = 500 px, principal
/// point at the centre, depth in 0.25 mm counts, target id 3, the arm at the home pose.
pub fn test_frame_meta(w: u32, h: u32) -> dynamo_io::recording::FrameMeta {
    dynamo_io::recording::FrameMeta {
        width: w,
        height: h,
        fx: 500.0,
        fy: 500.0,
        cx: w as f32 / 2.0,
        cy: h as f32 / 2.0,
        depth_unit_m: 0.00025,
        target_id: 3,
        joint_positions_rad: dynamo_rt_config::DYNAMO_GRASP_HOME_POSE_RAD,
        capture_time_ns: 0,
        depth: String::new(),
        mask: String::new(),
        colour: None,
    }
}

/// The crop stage's view of a recorded frame with depth in metres (the shared original
/// samples).
pub fn metres_view(
    f: &dynamo_io::recording::RecordedFrame,
) -> dynamo_grasp::crop::ImageView<'_, dynamo_grasp::crop::MetresDepth<'_>> {
    let dynamo_io::recording::DepthData::Metres(depth) = &f.depth else {
        panic!("sample depth is float metres")
    };
    dynamo_grasp::crop::ImageView {
        width: f.meta.width as usize,
        height: f.meta.height as usize,
        intrinsics: [f.meta.fx, f.meta.fy, f.meta.cx, f.meta.cy],
        depth: dynamo_grasp::crop::MetresDepth(depth),
        mask: &f.mask,
        target_id: f.meta.target_id,
    }
}

#[allow(dead_code)]
static INSTALL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The repository's root (the tests' crate is tools/dynamo).
#[allow(dead_code)]
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// PYTHONPATH with the PyPI packages of tools/python/requirements.txt installed into
/// target/python-deps (once per target directory and requirements file).
#[allow(dead_code)]
pub fn python_deps() -> PathBuf {
    let repo = repo();
    let _guard = INSTALL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = repo.join("target/python-deps");
    let stamp = dir.join(".installed");
    let req = repo.join("tools/python/requirements.txt");
    let want = std::fs::read_to_string(&req).unwrap();
    if std::fs::read_to_string(&stamp).ok().as_deref() != Some(want.as_str()) {
        let out = std::process::Command::new("python3")
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
                "--target",
            ])
            .arg(&dir)
            .arg("-r")
            .arg(&req)
            .output()
            .expect("python3 with pip is needed for the Python tool tests");
        assert!(
            out.status.success(),
            "pip install failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::write(&stamp, &want).unwrap();
    }
    dir
}

/// `dynamo run --frames N --json --decisions LOG` with `--set`s, isolated: the report and
/// every decision line (the isolation checked clean afterwards).
#[allow(dead_code)]
pub fn run_logged(
    test: &str,
    frames: u64,
    sets: &[String],
) -> (serde_json::Value, Vec<serde_json::Value>) {
    let iso = Isolation::new(test);
    let dir = TempDir::new("runlog", test);
    let log = dir.join("decisions.jsonl");
    let mut args = vec![
        "run".to_string(),
        "--frames".into(),
        frames.to_string(),
        "--json".into(),
        "--decisions".into(),
        log.display().to_string(),
    ];
    for s in sets {
        args.extend(["--set".to_string(), s.clone()]);
    }
    args.extend(iso.args());
    let report = run_json(&args);
    let decisions = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    iso.assert_clean();
    (report, decisions)
}

/// `dynamo robot emulate --epick` on ephemeral ports (an RTDE controller and an EPick): the
/// process, the controller's address and the gripper's.
pub fn spawn_emulators() -> (Guard, String, String) {
    let mut emu = Guard::new(spawn(&[
        "robot".into(),
        "emulate".into(),
        "--bind".into(),
        "127.0.0.1:0".into(),
        "--epick".into(),
        "127.0.0.1:0".into(),
    ]));
    let mut out = std::io::BufReader::new(emu.child().stdout.take().unwrap());
    let mut line = |prefix: &str| {
        let mut l = String::new();
        std::io::BufRead::read_line(&mut out, &mut l).unwrap();
        l.trim()
            .strip_prefix(prefix)
            .unwrap_or_else(|| panic!("emulator said {l:?}"))
            .to_string()
    };
    let arm = line("listening on ");
    let epick = line("epick listening on ");
    (emu, arm, epick)
}
