//! `dynamo crop`, `dynamo scene`, `dynamo cluster`, `dynamo score`: the decision's steps on
//! files, through the same code the pipeline runs (`dynamo_grasp`, the `Decider`).

use crate::cli::{bad_input, load_config, read_input, ConfigArgs};
use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use dynamo_grasp::crop::{crop as crop_frame, CropScratch, DepthMetres, ImageView};
use dynamo_grasp::selection::Selector;
use dynamo_grasp::Decider;
use dynamo_io::npy::{write_npy_f32, write_npy_i32};
use dynamo_io::recording::{self, DepthData, MetaOverrides, Recording};
use dynamo_pipeline::frames::*;
use dynamo_rt_config::{CropMode, Scorer as ScorerKind};
use dynamo_synthetic::synthetic_frame;
use serde_json::json;
use std::path::PathBuf;
use std::process::ExitCode;

/// Meta flags for recordings without (or overriding) meta files.
#[derive(Args, Clone, Default)]
pub struct MetaArgs {
    /// Camera preset for meta-less directories: `dynamo-grasp` (fx = fy = 914.0148,
    /// principal point (230, 213), target from json_data_*.json).
    #[arg(long)]
    preset: Option<String>,
    /// Focal length x, pixels.
    #[arg(long)]
    fx: Option<f32>,
    /// Focal length y, pixels (default: fx).
    #[arg(long)]
    fy: Option<f32>,
    /// Principal point x, pixels.
    #[arg(long)]
    cx: Option<f32>,
    /// Principal point y, pixels.
    #[arg(long)]
    cy: Option<f32>,
    /// Target instance id.
    #[arg(long)]
    target: Option<u32>,
    /// Frame index within the directory.
    #[arg(long, default_value_t = 0)]
    frame: usize,
}

impl MetaArgs {
    /// The meta overrides these flags select.
    pub fn overrides(&self) -> Result<MetaOverrides> {
        let mut o = match self.preset.as_deref() {
            None => MetaOverrides::default(),
            Some("dynamo-grasp") => MetaOverrides::dynamo_grasp(),
            Some(other) => {
                return bad_input(format!("unknown --preset {other:?} (known: dynamo-grasp)"))
            }
        };
        if self.fx.is_some() {
            o.fx = self.fx;
        }
        if self.fy.is_some() {
            o.fy = self.fy;
        } else if self.fx.is_some() {
            o.fy = self.fx;
        }
        if self.cx.is_some() {
            o.cx = self.cx;
        }
        if self.cy.is_some() {
            o.cy = self.cy;
        }
        if self.target.is_some() {
            o.target_id = self.target;
        }
        Ok(o)
    }
}

/// `dynamo crop DIR`
#[derive(Args)]
pub struct CropArgs {
    /// Recording directory.
    dir: PathBuf,
    /// Crop mode.
    #[arg(long, value_parser = ["original", "metric"], default_value = "metric")]
    mode: String,
    /// Output .npy (float32, 4x256x256).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    meta: MetaArgs,
    #[command(flatten)]
    config: ConfigArgs,
}

pub(crate) fn load_frame(
    dir: &std::path::Path,
    meta: &MetaArgs,
) -> Result<recording::RecordedFrame> {
    let rec = read_input(Recording::open(dir, meta.overrides()?))?;
    if meta.frame >= rec.len() {
        return bad_input(format!(
            "--frame {} but {} holds {} frame(s)",
            meta.frame,
            dir.display(),
            rec.len()
        ));
    }
    read_input(rec.load(meta.frame))
}

/// A recorded frame's depth, in whichever form it was stored.
pub struct RecordedDepth<'a>(&'a DepthData, f32);

impl DepthMetres for RecordedDepth<'_> {
    #[inline]
    fn depth_m(&self, i: usize) -> f32 {
        match self.0 {
            DepthData::Metres(m) => m[i],
            DepthData::Counts(c) => c[i] as f32 * self.1,
        }
    }
    fn as_counts(&self) -> Option<(&[u16], f32)> {
        match self.0 {
            DepthData::Counts(c) => Some((c, self.1)),
            DepthData::Metres(_) => None,
        }
    }
}

/// The crop's view of a recorded frame.
pub fn view_of(f: &recording::RecordedFrame) -> ImageView<'_, RecordedDepth<'_>> {
    ImageView {
        width: f.meta.width as usize,
        height: f.meta.height as usize,
        intrinsics: [f.meta.fx, f.meta.fy, f.meta.cx, f.meta.cy],
        depth: RecordedDepth(&f.depth, f.meta.depth_unit_m),
        mask: &f.mask,
        target_id: f.meta.target_id,
    }
}

pub(crate) fn validate_meta(f: &recording::RecordedFrame) -> Result<()> {
    let m = &f.meta;
    let focal_ok = |f: f32| f.is_finite() && f > 0.0;
    if !focal_ok(m.fx) || !focal_ok(m.fy) {
        return bad_input(format!(
            "fx = {}, fy = {}: focal lengths must be finite and > 0",
            m.fx, m.fy
        ));
    }
    if !(m.cx >= 0.0 && m.cx <= m.width as f32 && m.cy >= 0.0 && m.cy <= m.height as f32) {
        return bad_input(format!(
            "principal point ({}, {}) is outside the {}x{} image",
            m.cx, m.cy, m.width, m.height
        ));
    }
    let any_valid = (0..f.mask.len()).any(|i| {
        let d = f.depth_m(i);
        d.is_finite() && d > 0.0
    });
    if !any_valid {
        return bad_input("depth has no valid pixel (all zero or NaN)");
    }
    Ok(())
}

/// Crop one recorded frame into a boxed tensor (for `crop` and `score`).
pub fn crop_recorded(
    f: &recording::RecordedFrame,
    cfg: &dynamo_rt_config::CropConfig,
) -> Result<Box<CropTensor>> {
    validate_meta(f)?;
    let mut t = boxed_zeroed::<CropTensor>();
    let mut scratch = CropScratch::new();
    crop_frame(&view_of(f), cfg, &mut scratch, &mut t).map_err(|r| {
        anyhow!(
            "frame rejected: {} (target id {})",
            r.name(),
            f.meta.target_id
        )
    })?;
    t.joint_positions_rad = f.meta.joint_positions_rad;
    Ok(t)
}

/// `dynamo crop`
pub fn crop(a: CropArgs) -> Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    cfg.crop.mode = if a.mode == "original" {
        CropMode::Original
    } else {
        CropMode::Metric
    };
    let f = load_frame(&a.dir, &a.meta)?;
    let t = crop_recorded(&f, &cfg.crop)?;
    write_npy_f32(
        &a.out,
        &[4, GRID as u64, GRID as u64],
        &t.data[..4 * GRID * GRID],
    )?;
    println!(
        "wrote {} (4x256x256 float32, mode {}, target {}, {} target cells, window origin ({}, {}) step {} px)",
        a.out.display(),
        a.mode,
        t.target_id,
        t.target_cells,
        t.grid_to_pixel.origin_u,
        t.grid_to_pixel.origin_v,
        t.grid_to_pixel.step_px
    );
    Ok(ExitCode::SUCCESS)
}

/// `dynamo scene`
#[derive(Args)]
pub struct SceneArgs {
    /// Scene seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output directory (replay format).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    config: ConfigArgs,
}

fn turbo(t: f32) -> [u8; 3] {
    // A compact blue-green-yellow-red ramp for the depth preview.
    let t = t.clamp(0.0, 1.0);
    let r = (255.0 * (1.5 - (4.0 * t - 3.0).abs()).clamp(0.0, 1.0)) as u8;
    let g = (255.0 * (1.5 - (4.0 * t - 2.0).abs()).clamp(0.0, 1.0)) as u8;
    let b = (255.0 * (1.5 - (4.0 * t - 1.0).abs()).clamp(0.0, 1.0)) as u8;
    [r, g, b]
}

/// `dynamo scene`
pub fn scene(a: SceneArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let sf = synthetic_frame(&cfg, a.seed);
    let f = &sf.frame;
    let meta_path = recording::write_frame_with_colour(
        &a.out,
        0,
        &f.frame_meta(),
        &f.depth,
        &f.mask,
        f.colour.as_deref(),
    )?;
    // Preview: depth colour map, target outlined in white, other objects in grey.
    let (w, h) = (f.width as usize, f.height as usize);
    let valid: Vec<f32> = f
        .depth
        .iter()
        .filter(|&&d| d > 0)
        .map(|&d| d as f32 * f.depth_unit_m)
        .collect();
    let lo = valid.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = valid.iter().copied().fold(0.0f32, f32::max);
    let mut rgb = vec![0u8; w * h * 3];
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let d = f.depth[i] as f32 * f.depth_unit_m;
            let mut c = if f.depth[i] == 0 {
                [0, 0, 0]
            } else {
                turbo((d - lo) / (hi - lo).max(1e-6))
            };
            let m = f.mask[i];
            let edge = m != 0
                && [(0i64, 1i64), (1, 0), (0, -1), (-1, 0)]
                    .iter()
                    .any(|(dv, du)| {
                        let (vv, uu) = (v as i64 + dv, u as i64 + du);
                        vv < 0
                            || uu < 0
                            || vv >= h as i64
                            || uu >= w as i64
                            || f.mask[vv as usize * w + uu as usize] != m
                    });
            if edge {
                c = if m as u32 == f.target_id {
                    [255, 255, 255]
                } else {
                    [128, 128, 128]
                };
            }
            rgb[i * 3..i * 3 + 3].copy_from_slice(&c);
        }
    }
    let preview = a.out.join("frame_000000_preview.png");
    dynamo_io::png::write_png_rgb(&preview, w, h, &rgb)?;
    let objects: Vec<_> = sf
        .scene
        .objects
        .iter()
        .map(|o| {
            json!({"id": o.id, "shape": format!("{:?}", o.shape), "position_m": o.position.to_array(), "mass_kg": o.mass_kg})
        })
        .collect();
    std::fs::write(
        a.out.join("scene.json"),
        serde_json::to_string_pretty(
            &json!({"seed": sf.scene.seed, "target_id": f.target_id, "objects": objects}),
        )?,
    )
    .context("writing scene.json")?;
    println!(
        "wrote {} and {} (target id {}, {} objects)",
        meta_path.display(),
        preview.display(),
        f.target_id,
        sf.scene.objects.len()
    );
    Ok(ExitCode::SUCCESS)
}

/// `dynamo cluster`
#[derive(Args)]
pub struct ClusterArgs {
    /// Affordance map, float32 .npy of shape (256, 256).
    #[arg(long)]
    map: PathBuf,
    /// Target mask .npy (256, 256), non-zero = target.
    #[arg(long)]
    mask: PathBuf,
    /// Write the per-pixel DBSCAN labels (int32; -1 noise, -2 below threshold).
    #[arg(long)]
    labels: Option<PathBuf>,
    /// JSON output.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    config: ConfigArgs,
}

fn read_grid(path: &std::path::Path, what: &str) -> Result<Vec<f32>> {
    let (shape, data) = read_input(dynamo_io::npy::read_npy_f32(path))?;
    if shape != [GRID as u64, GRID as u64] {
        return bad_input(format!(
            "{what} {}: shape {shape:?}, expected [256, 256]",
            path.display()
        ));
    }
    Ok(data)
}

/// `dynamo cluster`
pub fn cluster(a: ClusterArgs) -> Result<ExitCode> {
    let cfg = load_config(&a.config)?;
    let map = read_grid(&a.map, "--map")?;
    let mask: Vec<f32> = read_grid(&a.mask, "--mask")?
        .into_iter()
        .map(|m| if m != 0.0 { 1.0 } else { 0.0 })
        .collect();
    let mut sel = Selector::new(&cfg.cluster);
    let picks = sel.rank(&map, &mask).to_vec();
    if let Some(p) = &a.labels {
        write_npy_i32(p, &[GRID as u64, GRID as u64], sel.labels())?;
    }
    let out: Vec<_> = picks
        .iter()
        .take(cfg.cluster.max_candidates)
        .map(|p| json!({"row": p.row, "col": p.col, "pixel": [p.col, p.row], "score": p.score, "cluster_size": p.size}))
        .collect();
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"candidates": out}))?
        );
    } else {
        for (i, p) in picks.iter().take(cfg.cluster.max_candidates).enumerate() {
            println!(
                "#{i}: row {} col {} score {:.4} size {}",
                p.row, p.col, p.score, p.size
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `dynamo score DIR`
#[derive(Args)]
pub struct ScoreArgs {
    /// Recording directory.
    dir: PathBuf,
    /// Analytic scorer.
    #[arg(long, value_parser = ["centroid", "seal"], default_value = "seal")]
    method: String,
    /// JSON output.
    #[arg(long)]
    json: bool,
    /// Write a picture: depth in grey, the target in the frame's mask (or, with
    /// `segment.mode = "depth"`, every segment) in colour, the chosen pixel as a cross.
    #[arg(long, value_name = "FILE.png")]
    picture: Option<PathBuf>,
    #[command(flatten)]
    meta: MetaArgs,
    #[command(flatten)]
    config: ConfigArgs,
}

/// A picture of a scored frame: depth in grey (near = bright), `mask` ids in colour
/// (`only` = one id), a red cross at `pixel`.
fn score_picture(
    f: &dynamo_io::recording::RecordedFrame,
    mask: &[u8],
    only: Option<u32>,
    pixel: [i64; 2],
) -> Vec<u8> {
    let (w, h) = (f.meta.width as usize, f.meta.height as usize);
    let depths: Vec<f32> = (0..w * h)
        .map(|i| f.depth_m(i))
        .filter(|z| *z > 0.0 && z.is_finite())
        .collect();
    let (lo, hi) = depths
        .iter()
        .fold((f32::MAX, 0.0f32), |(a, b), &z| (a.min(z), b.max(z)));
    let palette = |id: u8| -> [u8; 3] {
        let k = (id as u32).wrapping_mul(2_654_435_761);
        [
            (k >> 24) as u8 | 0x40,
            (k >> 16) as u8 | 0x40,
            (k >> 8) as u8 | 0x40,
        ]
    };
    let mut rgb = vec![0u8; w * h * 3];
    for i in 0..w * h {
        let z = f.depth_m(i);
        let g = if z > 0.0 && hi > lo {
            (255.0 * (1.0 - (z - lo) / (hi - lo))).clamp(0.0, 255.0) as u8
        } else {
            0
        };
        let id = mask[i];
        let c = if id != 0 && only.is_none_or(|t| t == id as u32) {
            let p = palette(id);
            [
                ((p[0] as u16 + g as u16) / 2) as u8,
                ((p[1] as u16 + g as u16) / 2) as u8,
                ((p[2] as u16 + g as u16) / 2) as u8,
            ]
        } else {
            [g / 2, g / 2, g / 2]
        };
        rgb[3 * i..3 * i + 3].copy_from_slice(&c);
    }
    for d in -8i64..=8 {
        for (u, v) in [(pixel[0] + d, pixel[1]), (pixel[0], pixel[1] + d)] {
            if u >= 0 && v >= 0 && (u as usize) < w && (v as usize) < h {
                let i = v as usize * w + u as usize;
                rgb[3 * i..3 * i + 3].copy_from_slice(&[255, 0, 0]);
            }
        }
    }
    rgb
}

/// `dynamo score`
pub fn score(a: ScoreArgs) -> Result<ExitCode> {
    let mut cfg = load_config(&a.config)?;
    cfg.infer.scorer = if a.method == "centroid" {
        ScorerKind::Centroid
    } else {
        ScorerKind::Seal
    };
    let f = load_frame(&a.dir, &a.meta)?;
    validate_meta(&f)?;
    let mut decider = Decider::new(&cfg)?;
    let ranked = decider
        .crop_and_rank(&view_of(&f), &f.meta.joint_positions_rad)
        .map_err(|r| {
            anyhow!(
                "frame rejected: {} (target id {})",
                r.name(),
                f.meta.target_id
            )
        })?;
    let n = ranked.len();
    if n == 0 {
        bail!("no grasp candidate on target {}", f.meta.target_id);
    }
    let c = ranked[0];
    let pixel = [c.pixel_u.round() as i64, c.pixel_v.round() as i64];
    let on_target = {
        let (u, v) = (pixel[0] as usize, pixel[1] as usize);
        u < f.meta.width as usize
            && v < f.meta.height as usize
            && f.mask[v * f.meta.width as usize + u] as u32 == f.meta.target_id
    };
    let depth_at = f.depth_m(pixel[1] as usize * f.meta.width as usize + pixel[0] as usize);
    let pixels = (f.meta.width * f.meta.height) as usize;
    let at = pixel[1] as usize * f.meta.width as usize + pixel[0] as usize;
    // With the built-in segmentation: what it made of the frame, and whether the chosen
    // pixel lies on any object of the frame's own mask (when the recording has one).
    let segmented = decider
        .crop
        .segmentation(pixels)
        .map(|(_, target, segments)| {
            json!({
                "segments": segments, "target_segment": target,
                "pixel_on_an_object_of_the_recorded_mask": f.mask.get(at).is_some_and(|&m| m != 0),
            })
        });
    if let Some(path) = &a.picture {
        let rgb = match decider.crop.segmentation(pixels) {
            Some((mask, _, _)) => score_picture(&f, mask, None, pixel),
            None => score_picture(&f, &f.mask, Some(f.meta.target_id), pixel),
        };
        dynamo_io::png::write_png_rgb(path, f.meta.width as usize, f.meta.height as usize, &rgb)?;
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "method": a.method, "target_id": f.meta.target_id, "pixel": pixel,
                "on_target": on_target, "s_deform": c.seal_score, "score": c.score,
                "p_m": c.point_m, "v": c.approach, "depth_at_pixel_m": depth_at,
                "candidates": n, "segmentation": segmented,
            }))?
        );
    } else {
        println!(
            "{}: pixel ({}, {}) on target {} = {}, S_deform {:.4}, p {:?} m, v {:?}",
            a.method,
            pixel[0],
            pixel[1],
            f.meta.target_id,
            on_target,
            c.seal_score,
            c.point_m,
            c.approach
        );
    }
    Ok(ExitCode::SUCCESS)
}
