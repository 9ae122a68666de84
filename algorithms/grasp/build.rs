//! Builds `cpp/joint_trajectory.cpp` (ruckig with six compile-time DoFs, see that file) against
//! the headers of the ruckig crate this crate depends on, with the flags that crate builds its
//! own library with. The crate's directory comes from `cargo metadata` (offline: the crate is
//! already downloaded when build scripts run), so vendored and registry builds both work.

use std::path::PathBuf;
use std::process::Command;

fn ruckig_dir() -> PathBuf {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("Cargo.toml");
    let out = Command::new(cargo)
        // Only this target's packages: the others (e.g. Windows-only crates) are not
        // downloaded, and offline metadata would fail on them.
        .args([
            "metadata",
            "--offline",
            "--format-version",
            "1",
            "--filter-platform",
        ])
        .arg(std::env::var("TARGET").expect("cargo sets TARGET for build scripts"))
        .arg("--manifest-path")
        .arg(&manifest)
        .output()
        .expect("running cargo metadata to find the ruckig crate");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("cargo metadata JSON");
    let pkg = v["packages"]
        .as_array()
        .and_then(|ps| ps.iter().find(|p| p["name"] == "ruckig"))
        .expect("the ruckig package in cargo metadata");
    PathBuf::from(pkg["manifest_path"].as_str().expect("manifest_path"))
        .parent()
        .expect("the ruckig crate's directory")
        .to_path_buf()
}

fn main() {
    let ruckig = ruckig_dir();
    cc::Build::new()
        .cpp(true)
        .file("cpp/joint_trajectory.cpp")
        .include(ruckig.join("include"))
        .include(ruckig.join("third_party"))
        // As the ruckig crate builds itself (src/wrapper/rust_build.rs), so that the classes
        // this file instantiates have the layout of the library's.
        .flag("-DWITH_CLOUD_CLIENT=ON")
        .std("c++20")
        .compile("dynamo_joint_trajectory");
    println!("cargo:rerun-if-changed=cpp/joint_trajectory.cpp");
    println!("cargo:rerun-if-changed=build.rs");
}
