//! Recordings: a directory of frames, each a JSON meta file plus depth and mask images.
//!
//! ```text
//! frame_000000.json        {"width", "height", "fx", "fy", "cx", "cy", "depth_unit_m",
//!                           "target_id", "joint_positions_rad", "capture_time_ns",
//!                           "depth": "frame_000000_depth.png", "mask": "frame_000000_mask.png"}
//! frame_000000_depth.png   16-bit grey, depth in depth units (0 = invalid)
//! frame_000000_mask.png    8-bit grey, instance ids
//! ```
//! Depth may also be `.npy` (u16 in depth units, or f32/f64 metres) and the mask `.npy` (any
//! integer type with ids <= 255). Directories from the original DYNAMO-GRASP simulator
//! (`depth_image*.npy` + `segmask*.npy`, no meta) are read too; their intrinsics and target
//! id come from [`MetaOverrides`] (`--preset dynamo-grasp` or flags).
//!
//! Every reader error names the file and what is wrong with it. Files are opened through
//! `dynamo_rt_config::files`: regular files only (a FIFO or device is refused, never waited
//! on), with a size limit checked before reading, and the names a meta file gives must lie in
//! the recording's directory (no `..`, no absolute paths, no symlinks out).

pub use crate::files::RecordingError;
use crate::files::{check_dims, file_err, fmt_err, io_err};
use crate::npy::{npy_type, read_npy};
use crate::png::{read_png, write_png_grey};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Largest meta file read, bytes.
const MAX_META_BYTES: u64 = 1 << 20;

/// Per-frame meta data (the JSON file).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FrameMeta {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Metres per depth count (ignored for float depth files, which are metres).
    pub depth_unit_m: f32,
    /// Target instance id.
    pub target_id: u32,
    /// Joint positions at exposure, radians.
    #[serde(default)]
    pub joint_positions_rad: [f64; 6],
    /// Capture time, CLOCK_MONOTONIC ns (replay at recorded rate uses the differences).
    #[serde(default)]
    pub capture_time_ns: u64,
    /// Depth file, relative to the directory.
    pub depth: String,
    /// Mask file, relative to the directory.
    pub mask: String,
    /// Colour file (RGB8 PNG aligned to depth, the same size), relative to the directory;
    /// absent when the camera gives none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub colour: Option<String>,
}

/// Values that replace (or supply) meta fields for every frame of a directory.
#[derive(Debug, Clone, Default)]
pub struct MetaOverrides {
    /// Focal length x.
    pub fx: Option<f32>,
    /// Focal length y.
    pub fy: Option<f32>,
    /// Principal point x.
    pub cx: Option<f32>,
    /// Principal point y.
    pub cy: Option<f32>,
    /// Depth unit for integer depth files.
    pub depth_unit_m: Option<f32>,
    /// Target id.
    pub target_id: Option<u32>,
}

impl MetaOverrides {
    /// The DYNAMO-GRASP sample camera: fx = fy = 914.0148, principal point (230, 213) of the
    /// 640x480 crop. The target id is read from the directory's `json_data_*.json`
    /// (`object_id`) when not given.
    pub fn dynamo_grasp() -> Self {
        Self {
            fx: Some(914.0148),
            fy: Some(914.0148),
            cx: Some(230.0),
            cy: Some(213.0),
            depth_unit_m: Some(0.00025),
            target_id: None,
        }
    }
}

/// Depth pixels as stored.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthData {
    /// Integer counts of `depth_unit_m`.
    Counts(Vec<u16>),
    /// Metres.
    Metres(Vec<f32>),
}

/// One frame loaded from disk.
#[derive(Debug, Clone)]
pub struct RecordedFrame {
    /// Meta data (after overrides).
    pub meta: FrameMeta,
    /// Depth.
    pub depth: DepthData,
    /// Instance ids.
    pub mask: Vec<u8>,
    /// RGB8 colour aligned to depth (3 bytes a pixel), when recorded.
    pub colour: Option<Vec<u8>>,
}

impl RecordedFrame {
    /// Depth of pixel `i` in metres (0 = invalid).
    pub fn depth_m(&self, i: usize) -> f32 {
        match &self.depth {
            DepthData::Counts(c) => c[i] as f32 * self.meta.depth_unit_m,
            DepthData::Metres(m) => m[i],
        }
    }

    /// Depth as counts of `unit_m` (float depth is rounded; invalid/NaN/out of range -> 0).
    pub fn depth_counts(&self, unit_m: f32) -> Vec<u16> {
        match &self.depth {
            DepthData::Counts(c) if (unit_m - self.meta.depth_unit_m).abs() < 1e-12 => c.clone(),
            _ => (0..self.mask.len())
                .map(|i| {
                    let d = self.depth_m(i);
                    let c = (d / unit_m).round();
                    if d.is_finite() && d > 0.0 && c >= 1.0 && c <= u16::MAX as f32 {
                        c as u16
                    } else {
                        0
                    }
                })
                .collect(),
        }
    }
}

/// One frame's files in a directory (not yet loaded).
#[derive(Debug, Clone)]
pub struct FrameEntry {
    /// Meta file, or none for DYNAMO-GRASP layouts.
    pub meta_path: Option<PathBuf>,
    /// Depth file.
    pub depth_path: PathBuf,
    /// Mask file.
    pub mask_path: PathBuf,
}

/// An opened recording directory.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The directory.
    pub dir: PathBuf,
    /// Frames in order.
    pub entries: Vec<FrameEntry>,
    /// Overrides applied to every frame.
    pub overrides: MetaOverrides,
}

fn sorted_files(dir: &Path) -> Result<Vec<PathBuf>, RecordingError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| io_err(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    Ok(files)
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

impl Recording {
    /// Open a directory: `frame_*.json` frames, else DYNAMO-GRASP `depth_image*.npy` pairs.
    pub fn open(dir: &Path, overrides: MetaOverrides) -> Result<Self, RecordingError> {
        let files = sorted_files(dir)?;
        let mut entries = Vec::new();
        for f in &files {
            let name = file_name(f);
            if name.starts_with("frame_") && name.ends_with(".json") {
                let meta = read_meta(f)?;
                let inside = |name: &str| {
                    dynamo_rt_config::files::file_in_dir(dir, name)
                        .map_err(|e| fmt_err(f, e.to_string()))
                };
                entries.push(FrameEntry {
                    meta_path: Some(f.clone()),
                    depth_path: inside(&meta.depth)?,
                    mask_path: inside(&meta.mask)?,
                });
            }
        }
        if entries.is_empty() {
            for f in &files {
                let name = file_name(f);
                if let Some(rest) = name.strip_prefix("depth_image") {
                    if !name.ends_with(".npy") {
                        continue;
                    }
                    let mask = dir.join(format!("segmask{rest}"));
                    if !mask.exists() {
                        return Err(fmt_err(
                            f,
                            format!("no matching mask file {}", mask.display()),
                        ));
                    }
                    entries.push(FrameEntry {
                        meta_path: None,
                        depth_path: f.clone(),
                        mask_path: mask,
                    });
                }
            }
        }
        if entries.is_empty() {
            return Err(RecordingError::Empty(dir.display().to_string()));
        }
        let mut overrides = overrides;
        if overrides.target_id.is_none() && entries[0].meta_path.is_none() {
            overrides.target_id = dynamo_grasp_target(dir, &files);
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            entries,
            overrides,
        })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when there are no frames (never, after `open`).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The depth and mask files of frame `i` (for tools that read them with other software).
    pub fn files(&self, i: usize) -> (&Path, &Path) {
        let e = &self.entries[i];
        (&e.depth_path, &e.mask_path)
    }

    /// Load frame `i`.
    pub fn load(&self, i: usize) -> Result<RecordedFrame, RecordingError> {
        let e = &self.entries[i];
        let depth = read_depth(&e.depth_path)?;
        let (mask, mw, mh) = read_mask(&e.mask_path)?;
        let (depth, dw, dh) = depth;
        if (dw, dh) != (mw, mh) {
            return Err(fmt_err(
                &e.mask_path,
                format!(
                    "mask is {mw}x{mh} but depth {} is {dw}x{dh}",
                    e.depth_path.display()
                ),
            ));
        }
        let o = &self.overrides;
        let dir = self.dir.display().to_string();
        let missing = |field, flag| RecordingError::MissingMeta {
            dir: dir.clone(),
            field,
            flag,
        };
        let mut meta = match &e.meta_path {
            Some(p) => read_meta(p)?,
            None => FrameMeta {
                width: dw as u32,
                height: dh as u32,
                fx: o.fx.ok_or_else(|| missing("fx", "fx"))?,
                fy: o.fy.or(o.fx).ok_or_else(|| missing("fy", "fy"))?,
                cx: o.cx.ok_or_else(|| missing("cx", "cx"))?,
                cy: o.cy.ok_or_else(|| missing("cy", "cy"))?,
                depth_unit_m: o.depth_unit_m.unwrap_or(0.00025),
                target_id: o.target_id.ok_or_else(|| missing("target_id", "target"))?,
                joint_positions_rad: [0.0; 6],
                capture_time_ns: i as u64 * 33_333_333,
                depth: file_name(&e.depth_path),
                mask: file_name(&e.mask_path),
                colour: None,
            },
        };
        if let Some(v) = o.fx {
            meta.fx = v;
        }
        if let Some(v) = o.fy {
            meta.fy = v;
        }
        if let Some(v) = o.cx {
            meta.cx = v;
        }
        if let Some(v) = o.cy {
            meta.cy = v;
        }
        if let Some(v) = o.depth_unit_m {
            if matches!(depth, DepthData::Counts(_)) || e.meta_path.is_none() {
                meta.depth_unit_m = v;
            }
        }
        if let Some(v) = o.target_id {
            meta.target_id = v;
        }
        if (meta.width as usize, meta.height as usize) != (dw, dh) {
            return Err(fmt_err(
                &e.depth_path,
                format!(
                    "image is {dw}x{dh} but the meta file says {}x{}",
                    meta.width, meta.height
                ),
            ));
        }
        let colour = match &meta.colour {
            Some(name) => {
                let path = self.dir.join(name);
                let (rgb, cw, ch) = crate::png::read_png_rgb(&path)?;
                if (cw, ch) != (dw, dh) {
                    return Err(fmt_err(
                        &path,
                        format!(
                            "colour is {cw}x{ch} but depth {} is {dw}x{dh} (the colour plane \
                             must be aligned to depth, pixel for pixel)",
                            e.depth_path.display()
                        ),
                    ));
                }
                Some(rgb)
            }
            None => None,
        };
        Ok(RecordedFrame {
            meta,
            depth,
            mask,
            colour,
        })
    }
}

fn dynamo_grasp_target(dir: &Path, files: &[PathBuf]) -> Option<u32> {
    let _ = dir;
    files
        .iter()
        .filter(|f| file_name(f).starts_with("json_data_") && file_name(f).ends_with(".json"))
        .find_map(|f| {
            let text = std::fs::read_to_string(f).ok()?;
            let v: serde_json::Value = serde_json::from_str(&text).ok()?;
            v.get("object_id")?.as_u64().map(|x| x as u32)
        })
}

/// Read and parse a frame meta file.
pub fn read_meta(path: &Path) -> Result<FrameMeta, RecordingError> {
    let text =
        dynamo_rt_config::files::read_text_bounded(path, MAX_META_BYTES).map_err(file_err)?;
    serde_json::from_str(&text).map_err(|e| fmt_err(path, format!("bad frame meta: {e}")))
}

/// Read a depth image (.png 16-bit, or .npy u16 / f32 / f64). Returns data, width, height.
pub fn read_depth(path: &Path) -> Result<(DepthData, usize, usize), RecordingError> {
    if has_ext(path, "png") {
        let (pixels, w, h, bits) = read_png(path)?;
        if bits != 16 {
            return Err(fmt_err(
                path,
                format!("depth PNG must be 16-bit grey, got {bits}-bit"),
            ));
        }
        return Ok((DepthData::Counts(pixels), w, h));
    }
    let (npy, h, w) = read_npy(path)?;
    check_dims(path, w, h)?;
    let descr = npy_type(&npy);
    let data = match descr.trim_start_matches(['<', '|', '=']) {
        "u2" => DepthData::Counts(
            npy.into_vec::<u16>()
                .map_err(|e| fmt_err(path, e.to_string()))?,
        ),
        "f4" => DepthData::Metres(
            npy.into_vec::<f32>()
                .map_err(|e| fmt_err(path, e.to_string()))?,
        ),
        "f8" => DepthData::Metres(
            npy.into_vec::<f64>()
                .map_err(|e| fmt_err(path, e.to_string()))?
                .into_iter()
                .map(|x| x as f32)
                .collect(),
        ),
        other => {
            return Err(fmt_err(
                path,
                format!(
                    "depth .npy must be uint16 (depth units) or float32/64 (metres), got {other}"
                ),
            ))
        }
    };
    Ok((data, w, h))
}

/// Read a mask (.png 8-bit, or .npy of an integer type with ids 0..=255).
pub fn read_mask(path: &Path) -> Result<(Vec<u8>, usize, usize), RecordingError> {
    if has_ext(path, "png") {
        let (pixels, w, h, bits) = read_png(path)?;
        if pixels.iter().any(|&v| v > 255) {
            return Err(fmt_err(path, "mask ids must be <= 255"));
        }
        let _ = bits;
        return Ok((pixels.into_iter().map(|v| v as u8).collect(), w, h));
    }
    let (npy, h, w) = read_npy(path)?;
    check_dims(path, w, h)?;
    let descr = npy_type(&npy);
    let ids: Vec<i64> = match descr.trim_start_matches(['<', '|', '=']) {
        "u1" => npy
            .into_vec::<u8>()
            .map(|v| v.into_iter().map(i64::from).collect()),
        "i1" => npy
            .into_vec::<i8>()
            .map(|v| v.into_iter().map(i64::from).collect()),
        "u2" => npy
            .into_vec::<u16>()
            .map(|v| v.into_iter().map(i64::from).collect()),
        "i2" => npy
            .into_vec::<i16>()
            .map(|v| v.into_iter().map(i64::from).collect()),
        "u4" => npy
            .into_vec::<u32>()
            .map(|v| v.into_iter().map(i64::from).collect()),
        "i4" => npy
            .into_vec::<i32>()
            .map(|v| v.into_iter().map(i64::from).collect()),
        "i8" => npy.into_vec::<i64>(),
        other => {
            return Err(fmt_err(
                path,
                format!("mask .npy must be an integer type, got {other}"),
            ))
        }
    }
    .map_err(|e| fmt_err(path, e.to_string()))?;
    if let Some(bad) = ids.iter().find(|&&v| !(0..=255).contains(&v)) {
        return Err(fmt_err(path, format!("mask id {bad} outside 0..=255")));
    }
    Ok((ids.into_iter().map(|v| v as u8).collect(), w, h))
}

fn has_ext(p: &Path, ext: &str) -> bool {
    p.extension()
        .map(|e| e.eq_ignore_ascii_case(ext))
        .unwrap_or(false)
}

/// Write one frame in the recording format (`frame_NNNNNN.*`).
pub fn write_frame(
    dir: &Path,
    index: usize,
    meta_in: &FrameMeta,
    depth_counts: &[u16],
    mask: &[u8],
) -> Result<PathBuf, RecordingError> {
    write_frame_with_colour(dir, index, meta_in, depth_counts, mask, None)
}

/// Write one frame with an optional aligned RGB8 colour image (`frame_NNNNNN_colour.png`).
pub fn write_frame_with_colour(
    dir: &Path,
    index: usize,
    meta_in: &FrameMeta,
    depth_counts: &[u16],
    mask: &[u8],
    colour: Option<&[u8]>,
) -> Result<PathBuf, RecordingError> {
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let stem = format!("frame_{index:06}");
    let mut meta = meta_in.clone();
    meta.depth = format!("{stem}_depth.png");
    meta.mask = format!("{stem}_mask.png");
    meta.colour = colour.map(|_| format!("{stem}_colour.png"));
    let (w, h) = (meta.width as usize, meta.height as usize);
    write_png_grey(&dir.join(&meta.depth), w, h, depth_counts, true)?;
    let mask16: Vec<u16> = mask.iter().map(|&m| m as u16).collect();
    write_png_grey(&dir.join(&meta.mask), w, h, &mask16, false)?;
    if let (Some(rgb), Some(name)) = (colour, &meta.colour) {
        crate::png::write_png_rgb(&dir.join(name), w, h, rgb)?;
    }
    let meta_path = dir.join(format!("{stem}.json"));
    let text = serde_json::to_string_pretty(&meta).expect("meta serialises");
    std::fs::write(&meta_path, text).map_err(|e| io_err(&meta_path, e))?;
    Ok(meta_path)
}
