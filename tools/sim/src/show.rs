//! `dynamo sim show`: one grasp attempt as a picture for a human.
//!
//! Top row: the camera's view (depth as grey, the target tinted orange, other objects blue)
//! at four moments of the attempt, cropped around the grasp pixel, with the cup's contact
//! marked; below: commanded force, the force the seal needs now, and S_deform over time.
//! The first view also draws the tool chain (cup, rod, EPick body) and the arm's wrist and
//! forearm at the joints the reach stage checked last: the grasp pose of a planned attempt,
//! or where it stopped for a refusal, with the link that hit the pod in red and named in the
//! title. The first view also draws the approach as the sideways part of the tool axis from
//! the grasp pixel: minus the surface normal in white and, with `--approach predicted`, the
//! direction a GRASP-OPT model's roll and pitch maps turn it to in green (the attempt then
//! executes that one).

use crate::config::SimConfig;
use crate::episode::{command_of, grasp_at_cell, prepare, Episode};
use crate::grasp::{GraspResult, TraceSample};
use crate::label::{attempt, attempt_seed};
use crate::raster::{Canvas, Rgb, BLACK, GREY, PALETTE};
use crate::world::rotation_to_scene;
use dynamo_contract::{GRID, GRID_CELLS};
use dynamo_geometry::collision::LinkShape;
use dynamo_grasp::approach::{angle_between_rad, predicted_approach, AngleLimits, NormalFallback};
use dynamo_grasp::candidates::nearest_surface_cell;
use dynamo_grasp::crop::CropScratch;
use dynamo_grasp::planner::ReachPlanner;
use dynamo_grasp::planner::{ArmLink, LinkShapes};
use dynamo_grasp::Decider;
use dynamo_rt_config::Config;
use dynamo_synthetic::camera_model;
use dynamo_synthetic::scene::{render, CameraModel, Noise, Scene};
use std::path::Path;

/// Scale of the drawn approach lines: pixels per unit of the tool axis's component across the
/// camera's view (a tool axis 10 deg off the optical axis draws about 52 px).
const APPROACH_PX_PER_UNIT: f32 = 300.0;

/// Panel size of each camera view, pixels.
const PANEL: (usize, usize) = (320, 240);

/// Which approach `show` executes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShowApproach {
    /// Minus the surface normal (what the labels use).
    Normal,
    /// The configured model's roll and pitch maps at the cell, as the cluster stage applies
    /// them (GRASP-OPT); where they are not confident, the normal.
    Predicted,
}

/// What `show` produced.
pub struct ShowResult {
    /// The attempt.
    pub result: GraspResult,
    /// Grid cell used (row, col).
    pub cell: (usize, usize),
    /// Scene seed drawn.
    pub scene_seed: u64,
    /// The target's object id (its poses in `result.trace`).
    pub target_id: u8,
    /// The angle between the executed approach and minus the normal, degrees.
    pub approach_tilt_deg: f32,
    /// Why the predicted approach was not used (`spread`, `tilt`), if it was not.
    pub approach_fallback: Option<&'static str>,
}

fn scene_at(ep: &Episode, s: &TraceSample) -> Scene {
    let mut scene = ep.settled.scene.clone();
    for o in scene.objects.iter_mut() {
        if let Some((_, p, q)) = s.poses.iter().find(|(id, _, _)| *id == o.id) {
            o.position = glam::Vec3::from_array(*p);
            o.rotation = rotation_to_scene(rapier3d::glamx::Quat::from_array(*q));
        }
    }
    scene
}

fn tint(base: u8, c: Rgb) -> Rgb {
    let b = base as u16;
    [
        ((b + c[0] as u16) / 2) as u8,
        ((b + c[1] as u16) / 2) as u8,
        ((b + c[2] as u16) / 2) as u8,
    ]
}

/// Simulate the grasp at camera pixel (u, v) of scene `seed` and draw it into `out`.
pub fn show(
    cfg: &Config,
    sim: &SimConfig,
    seed: u64,
    pixel: (f32, f32),
    approach: ShowApproach,
    out: &Path,
) -> Result<ShowResult, String> {
    let mut planner = ReachPlanner::new(cfg);
    let mut scratch = CropScratch::new();
    let ep = prepare(cfg, sim, &planner, &mut scratch, seed).map_err(|e| e.to_string())?;
    let (w, h) = (ep.frame.width as f32, ep.frame.height as f32);
    if !(pixel.0 >= 0.0 && pixel.0 < w && pixel.1 >= 0.0 && pixel.1 < h) {
        return Err(format!(
            "--point {} {}: outside the {}x{} image",
            pixel.0, pixel.1, w, h
        ));
    }
    let (row, col) = ep.tensor.grid_to_pixel.cell(pixel.0, pixel.1);
    let (r, c) = (row.round(), col.round());
    if !(r >= 0.0 && c >= 0.0 && r < GRID as f32 && c < GRID as f32) {
        return Err(format!(
            "--point {} {}: outside the crop window around target {} (its cells cover pixels {:.0}..{:.0} x {:.0}..{:.0})",
            pixel.0,
            pixel.1,
            ep.frame.target_id,
            ep.tensor.grid_to_pixel.origin_u,
            ep.tensor.grid_to_pixel.pixel(0.0, 255.0).0,
            ep.tensor.grid_to_pixel.origin_v,
            ep.tensor.grid_to_pixel.pixel(255.0, 0.0).1,
        ));
    }
    let (r, c) = nearest_surface_cell(&ep.tensor, r as usize, c as usize).ok_or_else(|| {
        format!(
            "--point {} {}: no target surface within a few cells (target id {})",
            pixel.0, pixel.1, ep.frame.target_id
        )
    })?;
    let normal_radius = cfg.infer.normal_radius_m as f32;
    let mut g = grasp_at_cell(&ep, r * GRID + c, normal_radius, 0.0)
        .ok_or_else(|| format!("--point {} {}: no surface normal there", pixel.0, pixel.1))?;
    let normal_approach = g.candidate.approach;
    let mut approach_fallback = None;
    if approach == ShowApproach::Predicted {
        match predicted_at(cfg, &ep, r, c, normal_approach)? {
            Ok(v) => {
                g.candidate.approach = v;
                g.command = command_of(&ep, &g.candidate);
            }
            Err(why) => approach_fallback = Some(why),
        }
    }
    let approach_tilt_deg = angle_between_rad(g.candidate.approach, normal_approach).to_degrees();
    let target = ep.frame.target_id as u8;
    let rig = crate::grasp::GraspRig::from_config(cfg);
    let result = attempt(
        &ep,
        &g,
        sim,
        &rig,
        &mut planner,
        target,
        attempt_seed(ep.scene_seed, (r * GRID + c) as u64),
        true,
    );
    let joints = planner.last_joints();
    let links = joints.map(|q| planner.link_shapes(&q));
    let arrows = Approaches {
        normal: normal_approach,
        executed: g.candidate.approach,
        predicted: approach == ShowApproach::Predicted,
        fallback: approach_fallback,
        tilt_deg: approach_tilt_deg,
    };
    draw(
        cfg,
        &ep,
        &g.candidate,
        &result,
        links.as_ref(),
        &arrows,
        out,
    )?;
    Ok(ShowResult {
        result,
        cell: (r, c),
        scene_seed: ep.scene_seed,
        target_id: target,
        approach_tilt_deg,
        approach_fallback,
    })
}

/// The configured model's approach at cell (r, c), as the cluster stage takes it: `Ok(Ok(v))`
/// when its angle maps are confident there, `Ok(Err(why))` when it falls back to the normal.
fn predicted_at(
    cfg: &Config,
    ep: &Episode,
    r: usize,
    c: usize,
    normal_approach: [f32; 3],
) -> Result<Result<[f32; 3], &'static str>, String> {
    let mut decider = Decider::new(cfg).map_err(|e| e.to_string())?;
    let mut ranked = [dynamo_contract::GraspCandidate::default(); 1];
    decider
        .rank_tensor(&ep.tensor, &mut ranked)
        .map_err(|e| format!("--approach predicted: the scorer rejected the frame: {e:?}"))?;
    let maps = decider.maps();
    if maps.map_count < 3 {
        return Err(format!(
            "--approach predicted: the scorer ({:?}, model {}) gives no roll and pitch maps; \
             use a GRASP-OPT model (--set infer.scorer=\"model\" --set infer.builtin_model=\"grasp-opt\")",
            cfg.infer.scorer,
            cfg.infer.builtin_model.name()
        ));
    }
    let limits = AngleLimits {
        spread_max_rad: cfg.cluster.angle_spread_max_deg.to_radians(),
        max_tilt_rad: cfg.cluster.max_approach_tilt_deg.to_radians(),
    };
    let roll = &maps.maps[GRID_CELLS..2 * GRID_CELLS];
    let pitch = &maps.maps[2 * GRID_CELLS..3 * GRID_CELLS];
    Ok(
        predicted_approach(&ep.tensor, roll, pitch, r, c, normal_approach, &limits).map_err(
            |why| match why {
                NormalFallback::Spread => "spread",
                NormalFallback::Tilt => "tilt",
            },
        ),
    )
}

/// The approach directions drawn in the first view (camera frame).
struct Approaches {
    normal: [f32; 3],
    executed: [f32; 3],
    predicted: bool,
    fallback: Option<&'static str>,
    tilt_deg: f32,
}

/// Project a base-frame point into the (base-frame) camera's image.
fn project(cam: &CameraModel, p: &nalgebra::Vector3<f64>) -> Option<(f32, f32)> {
    let q = cam.rotation.transpose()
        * (glam::Vec3::new(p.x as f32, p.y as f32, p.z as f32) - cam.position);
    (q.z > 0.01).then(|| (cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy))
}

/// Outline of a link: its two end rings and four lines along it.
fn draw_link(
    canvas: &mut Canvas,
    cam: &CameraModel,
    link: &LinkShape,
    to_panel: impl Fn((f32, f32)) -> (i64, i64),
    colour: Rgb,
) {
    let axis = link.b - link.a;
    let len = axis.norm();
    if len < 1e-9 {
        return;
    }
    let u = axis / len;
    let helper = if u.x.abs() < 0.9 {
        nalgebra::Vector3::x()
    } else {
        nalgebra::Vector3::y()
    };
    let e1 = u.cross(&helper).normalize();
    let e2 = u.cross(&e1);
    const N: usize = 16;
    let ring = |c: nalgebra::Vector3<f64>| -> Vec<Option<(i64, i64)>> {
        (0..=N)
            .map(|i| {
                let t = i as f64 * std::f64::consts::TAU / N as f64;
                project(cam, &(c + (e1 * t.cos() + e2 * t.sin()) * link.radius)).map(&to_panel)
            })
            .collect()
    };
    let (ra, rb) = (ring(link.a), ring(link.b));
    for r in [&ra, &rb] {
        for w in r.windows(2) {
            if let (Some(p), Some(q)) = (w[0], w[1]) {
                canvas.line(p.0, p.1, q.0, q.1, colour, 1);
            }
        }
    }
    for i in (0..N).step_by(N / 4) {
        if let (Some(p), Some(q)) = (ra[i], rb[i]) {
            canvas.line(p.0, p.1, q.0, q.1, colour, 1);
        }
    }
}

fn draw(
    cfg: &Config,
    ep: &Episode,
    cand: &dynamo_contract::GraspCandidate,
    result: &GraspResult,
    links: Option<&LinkShapes>,
    arrows: &Approaches,
    out: &Path,
) -> Result<(), String> {
    let cam_base = camera_model(cfg, &ep.frame.joints_rad);
    let cam = ep.bin.camera_to_bin(&cam_base);
    let chart_h = 260usize;
    let header = 40usize;
    let width = PANEL.0 * 4;
    let mut canvas = Canvas::new(width, header + PANEL.1 + 24 + chart_h);
    let title = format!(
        "seed {}  target {}  pixel ({:.0}, {:.0})  ->  {}  score {:.2}  p_move {:.3}  S {:.2}  f {:.1} N",
        ep.seed,
        ep.frame.target_id,
        cand.pixel_u,
        cand.pixel_v,
        result.outcome.name(),
        result.score,
        result.p_move,
        result.s_deform,
        result.force_n
    );
    canvas.text(8, 6, &title, BLACK, 2);
    let detail = match (&result.reach_refusal, &result.first_touch) {
        (Some(r), _) => format!("reach stage: {}", r.label()),
        (None, Some(t)) => format!(
            "the {} touched {} first",
            t.part,
            match (t.object, t.wall) {
                (Some(id), _) => format!("object {id}"),
                (None, Some(w)) => format!("the bin's {w}"),
                (None, None) => "the bin".into(),
            }
        ),
        _ => String::new(),
    };
    canvas.text(8, 24, &detail, [180, 0, 0], 1);
    let approach_note = match (arrows.predicted, arrows.fallback) {
        (false, _) => "approach: minus the normal (white)".to_string(),
        (true, None) => format!(
            "approach: predicted (green), {:.1} deg from the normal (white)",
            arrows.tilt_deg
        ),
        (true, Some(why)) => {
            format!("approach: the normal (white); predicted not confident: {why}")
        }
    };
    canvas.text((width / 2) as i64, 24, &approach_note, [0, 110, 0], 1);
    // Moments: first contact, thirds, last step (or the observation when no physics ran).
    let samples: Vec<Option<&TraceSample>> = if result.trace.is_empty() {
        vec![None]
    } else {
        let n = result.trace.len() - 1;
        [0, n / 3, 2 * n / 3, n]
            .iter()
            .map(|&k| Some(&result.trace[k]))
            .collect()
    };
    let (cu, cv) = (cand.pixel_u as i64, cand.pixel_v as i64);
    let (ox, oy) = (cu - PANEL.0 as i64 / 2, cv - PANEL.1 as i64 / 2);
    for (k, s) in samples.iter().enumerate() {
        let scene = match s {
            Some(s) => scene_at(ep, s),
            None => ep.settled.scene.clone(),
        };
        let img = render(
            &scene,
            &cam,
            Noise {
                sigma_m: 0.0,
                dropout: 0.0,
            },
            0,
        );
        let px = (k * PANEL.0) as i64;
        // Grey over the depth range shown in the panel.
        let (mut near, mut far) = (f32::INFINITY, 0.0f32);
        for y in 0..PANEL.1 as i64 {
            for x in 0..PANEL.0 as i64 {
                let (u, v) = (ox + x, oy + y);
                if u >= 0 && v >= 0 && u < img.width as i64 && v < img.height as i64 {
                    let d = img.depth_m[v as usize * img.width + u as usize];
                    if d > 0.0 {
                        near = near.min(d);
                        far = far.max(d);
                    }
                }
            }
        }
        let span = (far - near).max(0.05);
        for y in 0..PANEL.1 as i64 {
            for x in 0..PANEL.0 as i64 {
                let (u, v) = (ox + x, oy + y);
                if u < 0 || v < 0 || u >= img.width as i64 || v >= img.height as i64 {
                    continue;
                }
                let i = v as usize * img.width + u as usize;
                let d = img.depth_m[i];
                let g = if d > 0.0 {
                    (40.0 + 215.0 * (1.0 - ((d - near) / span).clamp(0.0, 1.0))) as u8
                } else {
                    0
                };
                let col = match img.mask[i] {
                    0 => [g, g, g],
                    id if id as u32 == ep.frame.target_id => tint(g, PALETTE[1]),
                    _ => tint(g, PALETTE[0]),
                };
                canvas.put(px + x, header as i64 + y, col);
            }
        }
        if k == 0 {
            if let Some(links) = links {
                let hit = result
                    .reach_refusal
                    .and_then(|r| r.link)
                    .unwrap_or_default();
                let to_panel =
                    |(u, v): (f32, f32)| (px + u as i64 - ox, header as i64 + v as i64 - oy);
                canvas.clip = Some((
                    px,
                    header as i64,
                    px + PANEL.0 as i64,
                    (header + PANEL.1) as i64,
                ));
                for (shape, link) in links.iter().zip(ArmLink::ALL) {
                    let colour = if link.name() == hit {
                        [230, 20, 20]
                    } else if shape.flat_ends {
                        [240, 200, 0]
                    } else {
                        [0, 200, 220]
                    };
                    draw_link(&mut canvas, &cam_base, shape, to_panel, colour);
                }
                canvas.clip = None;
            }
            // The camera looks nearly along the approach, so a 3D line along it would
            // project to a dot: draw the tool axis's sideways part instead, from the grasp
            // pixel, APPROACH_PX_PER_UNIT pixels per unit of it.
            let mut draw_approach = |dir: [f32; 3], colour: Rgb| {
                let (mx, my) = (px + cu - ox, header as i64 + cv - oy);
                let (ex, ey) = (
                    mx - (dir[0] * APPROACH_PX_PER_UNIT) as i64,
                    my - (dir[1] * APPROACH_PX_PER_UNIT) as i64,
                );
                canvas.line(mx, my, ex, ey, BLACK, 4);
                canvas.line(mx, my, ex, ey, colour, 2);
            };
            draw_approach(arrows.normal, [255, 255, 255]);
            if arrows.predicted && arrows.fallback.is_none() {
                draw_approach(arrows.executed, [0, 220, 0]);
            }
        }
        // Grasp pixel.
        let (mx, my) = (px + cu - ox, header as i64 + cv - oy);
        canvas.line(mx - 8, my, mx + 8, my, [220, 0, 0], 2);
        canvas.line(mx, my - 8, mx, my + 8, [220, 0, 0], 2);
        let label = match s {
            Some(s) => format!("t = {:.2} s", s.t_s),
            None => "no contact".to_string(),
        };
        canvas.text(px + 6, (header + PANEL.1 + 6) as i64, &label, BLACK, 2);
    }
    // Force chart.
    let top = (header + PANEL.1 + 24) as i64;
    let (left, right, bottom) = (60i64, 60i64, 30i64);
    let pw = width as i64 - left - right;
    let ph = chart_h as i64 - bottom - 10;
    let t_max = result.trace.last().map(|s| s.t_s).unwrap_or(1.0).max(0.05);
    let f_max = result
        .trace
        .iter()
        .map(|s| s.force_n.max(s.required_n))
        .fold(1.0f32, f32::max)
        * 1.1;
    for k in 0..=5 {
        let y = top + ph - ph * k / 5;
        canvas.line(left, y, left + pw, y, GREY, 1);
        canvas.text(
            4,
            y - 3,
            &format!("{:.1}N", f_max * k as f32 / 5.0),
            BLACK,
            1,
        );
        canvas.text(
            left + pw + 6,
            y - 3,
            &format!("S {:.1}", k as f32 / 5.0),
            BLACK,
            1,
        );
    }
    canvas.line(left, top, left, top + ph, BLACK, 1);
    canvas.line(left, top + ph, left + pw, top + ph, BLACK, 1);
    canvas.text(left, top + ph + 10, "0 s", BLACK, 1);
    canvas.text(
        left + pw - 40,
        top + ph + 10,
        &format!("{t_max:.2} s"),
        BLACK,
        1,
    );
    let x_of = |t: f32| left + (pw as f32 * t / t_max) as i64;
    let y_f = |f: f32| top + ph - (ph as f32 * (f / f_max)) as i64;
    let y_s = |s: f32| top + ph - (ph as f32 * s.clamp(0.0, 1.0)) as i64;
    for pair in result.trace.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        canvas.line(
            x_of(a.t_s),
            y_f(a.force_n),
            x_of(b.t_s),
            y_f(b.force_n),
            PALETTE[0],
            2,
        );
        if a.required_n > 0.0 && b.required_n > 0.0 {
            canvas.line(
                x_of(a.t_s),
                y_f(a.required_n),
                x_of(b.t_s),
                y_f(b.required_n),
                PALETTE[1],
                2,
            );
        }
        canvas.line(
            x_of(a.t_s),
            y_s(a.s_deform),
            x_of(b.t_s),
            y_s(b.s_deform),
            PALETTE[2],
            1,
        );
    }
    let legend = [
        ("force", PALETTE[0]),
        ("seal needs", PALETTE[1]),
        ("S_deform (right axis)", PALETTE[2]),
    ];
    let mut lx = left + 10;
    for (name, c) in legend {
        canvas.rect(lx, top + 4, lx + 14, top + 12, c);
        canvas.text(lx + 18, top + 4, name, BLACK, 1);
        lx += 30 + Canvas::text_width(name, 1);
    }
    canvas.write_png(out)
}
