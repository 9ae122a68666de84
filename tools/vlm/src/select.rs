//! The three rounds of the thesis' VLM method (chapter 4.3), from a frame to ranked grasp
//! candidates:
//!
//! 1. number `vlm.candidates` points on the target (the seal scorer's candidates, topped up
//!    from a grid spaced by the cup's radius; numbered in reading order so the numbers carry
//!    no ranking), show them on the colour crop beside the near-dark depth crop, and ask for
//!    the best five;
//! 2. draw the cup's ring at each of the five on a 2x3 grid and ask for a level per tile and
//!    the best tile;
//! 3. shift the winner's ring by `shift_fraction_of_radius` of its radius up, down, left and
//!    right, and ask again on a grid of the winner and its four shifts.
//!
//! p and v of every point come from the pipeline's candidate geometry (the crop tensor's
//! point, minus the fitted surface normal, the seal score; `dynamo_grasp::candidates`), so
//! the VLM chooses *where* and the method decides like the others. The ranking handed on is
//! round 3's choice, then its other tiles by level, then round 2's, then round 1's picks:
//! the reach filter walks it as it walks any method's candidates.
//!
//! A malformed answer is sent back with the parser's reason, up to `vlm.max_attempts` times
//! a round.

use crate::answers::{
    parse_grid, parse_initial, AnswerError, GridAnswer, InitialAnswer, GRID_TILES,
};
use crate::client::{AskError, Message, Part, VlmClient};
use crate::config::{CandidateSource, VlmConfig, VlmConfigError};
use crate::prompts::{self, PromptSizes};
use crate::raster::RgbImage;
use crate::views::{grid_picture, numbered_picture, ring_tile, Mark, VlmFrame};
use dynamo_contract::{CropTensor, GraspCandidate, GRID};
use dynamo_grasp::candidates::candidates_from_picks;
use dynamo_grasp::onnx::ModelError;
use dynamo_grasp::seal::SealParams;
use dynamo_grasp::selection::RankedPick;
use dynamo_grasp::Decider;
use dynamo_rt_config::{ClusterConfig, Config, Scorer};

/// Closest two numbered points may lie on the round 1 picture, pixels (a two-digit label is
/// 20 px wide).
const MIN_LABEL_SPACING_PX: f64 = 26.0;

/// Why the method gave no selection.
#[derive(Debug, thiserror::Error)]
pub enum VlmError {
    /// A `[vlm]` setting out of range.
    #[error(transparent)]
    Config(#[from] VlmConfigError),
    /// The seal scorer that proposes candidates could not start.
    #[error("seal scorer: {0}")]
    Scorer(#[from] ModelError),
    /// The frame cannot be asked about (no target, too few points on it).
    #[error("frame: {0}")]
    Frame(String),
    /// No answer came back.
    #[error("round {round}: {source}")]
    Ask {
        /// 1, 2 or 3.
        round: u8,
        /// Why.
        source: AskError,
    },
    /// Every attempt of a round was answered in a form the parser refuses.
    #[error("round {round}: {attempts} malformed answer(s), the last refused for: {reason} (answer: {answer:?})")]
    Malformed {
        /// 1, 2 or 3.
        round: u8,
        /// Attempts made.
        attempts: u32,
        /// The parser's reason for the last one.
        reason: AnswerError,
        /// The last answer (its start).
        answer: String,
    },
}

impl VlmError {
    /// Whether this is the method failing on this frame (no decision; an evaluation counts
    /// it as the scene's failure) rather than the set-up failing (which stops a run).
    pub fn is_frame_failure(&self) -> bool {
        matches!(self, Self::Frame(_) | Self::Malformed { .. })
    }
}

/// One round as it happened.
#[derive(Debug, Clone)]
pub struct Round {
    /// The prompt text.
    pub prompt: String,
    /// The pictures sent, with file-friendly names.
    pub images: Vec<(String, RgbImage)>,
    /// Every answer received, in order (retries after the first).
    pub answers: Vec<String>,
    /// Answers served from the cache.
    pub cached: usize,
}

/// What the method chose on one frame.
#[derive(Debug, Clone)]
pub struct VlmSelection {
    /// Ranked candidates, best first (what the reach filter walks).
    pub ranked: Vec<GraspCandidate>,
    /// Round 1's numbered candidates (number k + 1 is entry k).
    pub numbered: Vec<GraspCandidate>,
    /// Round 1's answer.
    pub initial: InitialAnswer,
    /// Round 2's tiles (the five picked) and answer.
    pub refine_tiles: Vec<GraspCandidate>,
    /// Round 2's answer.
    pub refine: GridAnswer,
    /// Round 3's tiles: the marks drawn and the candidate nearest each (none off the target).
    pub final_tiles: Vec<(Mark, Option<GraspCandidate>)>,
    /// Round 3's answer.
    pub finale: GridAnswer,
    /// The three rounds' prompts, pictures and answers.
    pub rounds: Vec<Round>,
}

/// The method's preallocated state: the client, the seal scorer that proposes points, and
/// the candidate geometry.
pub struct VlmSelector {
    cfg: VlmConfig,
    client: VlmClient,
    seal: Decider,
    geometry: ClusterConfig,
    seal_params: SealParams,
    normal_radius_m: f32,
    cup_radius_m: f64,
    proposals: Vec<GraspCandidate>,
}

impl VlmSelector {
    /// Check `vlm` and build the method for the cell `cfg`.
    pub fn new(cfg: &Config, vlm: &VlmConfig) -> Result<Self, VlmError> {
        vlm.validate()?;
        let mut seal_cfg = cfg.clone();
        seal_cfg.infer.scorer = Scorer::Seal;
        seal_cfg.cluster.max_candidates = vlm.candidates;
        let mut geometry = cfg.cluster.clone();
        // The VLM's choice is kept whatever its seal score; the reach filter still applies.
        geometry.min_seal_score = f32::NEG_INFINITY;
        geometry.max_candidates = usize::MAX;
        Ok(Self {
            cfg: vlm.clone(),
            client: VlmClient::new(vlm),
            seal: Decider::new(&seal_cfg)?,
            geometry,
            seal_params: SealParams::new(&cfg.infer, &cfg.tool),
            normal_radius_m: cfg.infer.normal_radius_m as f32,
            cup_radius_m: cfg.tool.cup_radius_m,
            proposals: vec![GraspCandidate::default(); vlm.candidates],
        })
    }

    /// The client (its URL, for messages).
    pub fn client(&self) -> &VlmClient {
        &self.client
    }

    /// Run the three rounds on `frame`, whose crop is `tensor`.
    pub fn select(
        &mut self,
        frame: &VlmFrame,
        tensor: &CropTensor,
    ) -> Result<VlmSelection, VlmError> {
        let (h_m, w_m) = frame.target_size_m().ok_or_else(|| {
            VlmError::Frame(format!(
                "target {} shows fewer than 10 pixels with depth",
                frame.target_id
            ))
        })?;
        let sizes = PromptSizes {
            object_height_cm: h_m * 100.0,
            object_width_cm: w_m * 100.0,
            cup_diameter_cm: 2.0 * self.cup_radius_m * 100.0,
        };
        let colour = frame.colour_image();
        let size = self.cfg.image_size_px;
        let tile = size / 2;
        let mut rounds = Vec::with_capacity(3);

        // Round 1: five of the numbered points.
        let bin = frame
            .target_window(0.6, 40)
            .expect("target_size_m found target pixels");
        let scale = crate::views::fit_scale(bin, size);
        let numbered = self.numbered_candidates(frame, tensor, MIN_LABEL_SPACING_PX / scale)?;
        let marks: Vec<Mark> = numbered.iter().map(mark_of).collect();
        let pictures = vec![
            (
                "round1-rgb".to_string(),
                numbered_picture(&colour, bin, &marks, size),
            ),
            (
                "round1-depth".to_string(),
                frame.depth_image(bin).crop_scaled(bin, scale),
            ),
        ];
        let prompt = prompts::initial(sizes);
        let (initial, round) =
            self.ask(1, prompt, pictures, |t| parse_initial(t, numbered.len()))?;
        rounds.push(round);

        // Round 2: the cup on each of the five.
        let object = frame.target_window(0.15, 12).expect("target pixels exist");
        let refine_tiles: Vec<GraspCandidate> =
            initial.points.iter().map(|&k| numbered[k - 1]).collect();
        let tiles: Vec<RgbImage> = refine_tiles
            .iter()
            .map(|c| {
                ring_tile(
                    &colour,
                    object,
                    mark_of(c),
                    self.radius_px(frame, mark_of(c)),
                    tile,
                )
            })
            .collect();
        let pictures = vec![("round2-grid".to_string(), grid_picture(&tiles))];
        let (refine, round) = self.ask(2, prompts::grid(sizes), pictures, parse_grid)?;
        rounds.push(round);

        // Round 3: the winner and its four shifts.
        let centre = mark_of(&refine_tiles[refine.best]);
        let d = self.cfg.shift_fraction_of_radius * self.radius_px(frame, centre);
        let marks = [
            centre,
            Mark {
                u: centre.u,
                v: centre.v - d,
            },
            Mark {
                u: centre.u,
                v: centre.v + d,
            },
            Mark {
                u: centre.u - d,
                v: centre.v,
            },
            Mark {
                u: centre.u + d,
                v: centre.v,
            },
        ];
        let final_tiles: Vec<(Mark, Option<GraspCandidate>)> = marks
            .iter()
            .enumerate()
            .map(|(k, m)| {
                let c = if k == 0 {
                    Some(refine_tiles[refine.best])
                } else {
                    self.candidate_at(tensor, m.u, m.v, 1.0)
                };
                (*m, c)
            })
            .collect();
        let tiles: Vec<RgbImage> = final_tiles
            .iter()
            .map(|(m, _)| ring_tile(&colour, object, *m, self.radius_px(frame, centre), tile))
            .collect();
        let pictures = vec![("round3-grid".to_string(), grid_picture(&tiles))];
        let (finale, round) = self.ask(3, prompts::grid(sizes), pictures, parse_grid)?;
        rounds.push(round);

        let ranked = ranking(
            &final_tiles,
            &finale,
            &refine_tiles,
            &refine,
            &initial,
            &numbered,
        );
        Ok(VlmSelection {
            ranked,
            numbered,
            initial,
            refine_tiles,
            refine,
            final_tiles,
            finale,
            rounds,
        })
    }

    /// Ask one round, retrying malformed answers with the parser's reason.
    fn ask<T>(
        &self,
        round: u8,
        prompt: String,
        images: Vec<(String, RgbImage)>,
        parse: impl Fn(&str) -> Result<T, AnswerError>,
    ) -> Result<(T, Round), VlmError> {
        let mut parts = vec![Part::Text(prompt.clone())];
        parts.extend(images.iter().map(|(_, img)| Part::Png(img.to_png())));
        let mut messages = vec![Message::user(parts)];
        let mut record = Round {
            prompt,
            images,
            answers: Vec::new(),
            cached: 0,
        };
        let mut last = None;
        for _ in 0..self.cfg.max_attempts {
            let a = self
                .client
                .ask(&messages)
                .map_err(|source| VlmError::Ask { round, source })?;
            record.cached += a.cached as usize;
            record.answers.push(a.text.clone());
            match parse(&a.text) {
                Ok(v) => return Ok((v, record)),
                Err(reason) => {
                    messages.push(Message::assistant(&a.text));
                    messages.push(Message::user(vec![Part::Text(prompts::correction(
                        &reason.to_string(),
                    ))]));
                    last = Some((reason, a.text));
                }
            }
        }
        let (reason, answer) = last.expect("max_attempts >= 1");
        Err(VlmError::Malformed {
            round,
            attempts: self.cfg.max_attempts,
            reason,
            answer: answer.chars().take(200).collect(),
        })
    }

    /// The cup's radius on the image at `m` (at the target's median depth where `m` has none).
    fn radius_px(&self, frame: &VlmFrame, m: Mark) -> f64 {
        frame
            .cup_radius_px(m.u, m.v, self.cup_radius_m)
            .unwrap_or_else(|| {
                let mut zs: Vec<f32> = (0..frame.mask.len())
                    .filter(|&i| frame.mask[i] as u32 == frame.target_id && frame.depth_m[i] > 0.0)
                    .map(|i| frame.depth_m[i])
                    .collect();
                zs.sort_by(f32::total_cmp);
                let z = zs.get(zs.len() / 2).copied().unwrap_or(1.0) as f64;
                self.cup_radius_m * frame.intrinsics[0] as f64 / z
            })
    }

    /// The candidate at camera pixel (u, v): the nearest target cell's p, v and seal score.
    fn candidate_at(&self, t: &CropTensor, u: f64, v: f64, score: f32) -> Option<GraspCandidate> {
        let (r, c) = t.grid_to_pixel.cell(u as f32, v as f32);
        let last = GRID as f32 - 0.5;
        if !(r >= -0.5 && c >= -0.5 && r < last && c < last) {
            return None;
        }
        let pick = RankedPick {
            row: r.round() as usize,
            col: c.round() as usize,
            score,
            size: 1,
            label: 0,
        };
        let mut out = [GraspCandidate::default()];
        let n = candidates_from_picks(
            t,
            &[pick],
            &self.geometry,
            &self.seal_params,
            self.normal_radius_m,
            None,
            &mut out,
        );
        (n == 1).then_some(out[0])
    }

    /// Round 1's points: the seal scorer's candidates (or none, for `grid`), topped up from a
    /// grid, at most `vlm.candidates`, in reading order. Points lie half the cup's radius
    /// apart (a finer choice than the cup itself resolves), but never closer than
    /// `min_spacing_px` camera pixels, so their numbers do not overlap on the picture.
    fn numbered_candidates(
        &mut self,
        frame: &VlmFrame,
        t: &CropTensor,
        min_spacing_px: f64,
    ) -> Result<Vec<GraspCandidate>, VlmError> {
        let b = frame
            .target_box()
            .ok_or_else(|| VlmError::Frame("no target pixels".into()))?;
        let centre = Mark {
            u: (b.x0 + b.width / 2) as f64,
            v: (b.y0 + b.height / 2) as f64,
        };
        let spacing = (0.5 * self.radius_px(frame, centre))
            .max(min_spacing_px)
            .max(2.0);
        // Points closer than this show the same cup placement (and their numbers overlap).
        let near = |a: &GraspCandidate, b: &GraspCandidate| {
            (a.pixel_u - b.pixel_u).hypot(a.pixel_v - b.pixel_v) < 0.9 * spacing as f32
        };
        let mut chosen: Vec<GraspCandidate> = Vec::with_capacity(self.cfg.candidates);
        if self.cfg.candidate_source == CandidateSource::Seal {
            let n = self.seal.rank_tensor(t, &mut self.proposals).unwrap_or(0);
            for c in &self.proposals[..n] {
                if !chosen.iter().any(|k| near(k, c)) {
                    chosen.push(*c);
                }
            }
        }
        let mut grid = Vec::new();
        let mut v = b.y0 as f64 + spacing / 2.0;
        while v < (b.y0 + b.height) as f64 {
            let mut u = b.x0 as f64 + spacing / 2.0;
            while u < (b.x0 + b.width) as f64 {
                let i = v as usize * frame.width + u as usize;
                if frame.mask[i] as u32 == frame.target_id && frame.depth_m[i] > 0.0 {
                    if let Some(c) = self.candidate_at(t, u, v, 0.0) {
                        grid.push(c);
                    }
                }
                u += spacing;
            }
            v += spacing;
        }
        let room = self.cfg.candidates.saturating_sub(chosen.len());
        let free: Vec<GraspCandidate> = grid
            .into_iter()
            .filter(|g| !chosen.iter().any(|c| near(c, g)))
            .collect();
        // Evenly over the grid when it holds more than there is room for.
        let take = room.min(free.len());
        chosen.extend((0..take).map(|k| free[k * free.len() / take.max(1)]));
        if chosen.len() < crate::answers::INITIAL_PICKS {
            return Err(VlmError::Frame(format!(
                "{} candidate point(s) on target {}, the first round needs at least {}",
                chosen.len(),
                frame.target_id,
                crate::answers::INITIAL_PICKS
            )));
        }
        let band = spacing as f32;
        chosen.sort_by(|a, b| {
            ((a.pixel_v / band).floor(), a.pixel_u)
                .partial_cmp(&((b.pixel_v / band).floor(), b.pixel_u))
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        Ok(chosen)
    }
}

fn mark_of(c: &GraspCandidate) -> Mark {
    Mark {
        u: c.pixel_u as f64,
        v: c.pixel_v as f64,
    }
}

/// Tiles of a grid answer, best first: the chosen one, then the others by level (stable).
fn by_level(answer: &GridAnswer) -> Vec<usize> {
    let mut order: Vec<usize> = (0..GRID_TILES).filter(|&k| k != answer.best).collect();
    order.sort_by_key(|&k| std::cmp::Reverse(answer.levels[k]));
    std::iter::once(answer.best).chain(order).collect()
}

/// Round 3's choice, its other tiles by level, round 2's by level, round 1's picks; each
/// point once (by crop cell), scored by the level the VLM gave it (/3).
fn ranking(
    final_tiles: &[(Mark, Option<GraspCandidate>)],
    finale: &GridAnswer,
    refine_tiles: &[GraspCandidate],
    refine: &GridAnswer,
    initial: &InitialAnswer,
    numbered: &[GraspCandidate],
) -> Vec<GraspCandidate> {
    let mut out: Vec<GraspCandidate> = Vec::new();
    let mut push = |c: GraspCandidate, score: f32| {
        if !out
            .iter()
            .any(|o| o.cell_row == c.cell_row && o.cell_col == c.cell_col)
        {
            out.push(GraspCandidate { score, ..c });
        }
    };
    for k in by_level(finale) {
        if let Some(c) = final_tiles[k].1 {
            push(c, finale.levels[k] as f32 / 3.0);
        }
    }
    for k in by_level(refine) {
        push(refine_tiles[k], refine.levels[k] as f32 / 3.0);
    }
    for &p in &initial.points {
        push(numbered[p - 1], 0.0);
    }
    out
}
