//! The whole per-frame pipeline: raw exposure in, display RGB8 out (architecture.md, "Data
//! flow of one frame").
//!
//! [`Pipeline::process`] = [`Pipeline::push_exposure`] (demosaic the incoming exposure, push
//! it into the exposure window) + [`Pipeline::render`] (HDR merge fused with RGBP -> LMSR,
//! goal histograms, adaptation step from the frame timestamps, both renderings, tone
//! mapping, kappa, RGB8). A still with several exposures pushes each and renders once.
//!
//! Two orders of the render: the first frame (and every frame with `fused = false`) runs
//! each stage over the whole frame, the goal and the tone mapper's analysis of the frame
//! before its render; every later frame runs the fused row pass (`fused.rs`): merge, counts
//! and render per row while the row is in cache, with the goal and the tone analysis of the
//! previous frame (docs/model.md, "The fused pass").
//!
//! Every buffer is made in [`Pipeline::new`] from the geometry, the CFA tile and plain
//! calibration structs ([`SensorParams`], [`DisplayParams`]); with `threads = 1` a frame
//! allocates nothing (`tests/alloc_pipeline.rs` counts). With more threads the pipeline owns
//! one rayon pool for every stage's bands. Each call from outside the pool hands it one job
//! (rayon's injector queue allocates a block every 63 jobs, so about one allocation per 63
//! frames); a caller that runs its frame loop inside [`Pipeline::install`] hands it none, and
//! then a frame allocates nothing with any number of threads (`tests/alloc_frame.rs`).
//!
//! Clocks. Model time comes only from the frames' timestamps. Stage timings in the
//! [`FrameReport`] use `std::time::Instant` when `measure_stages` is set: that is measurement
//! of the machine, not model time, and never feeds back into the output.

use std::time::Instant;

use crate::cfa::CfaTile;
use crate::color::ColorTransform;
use crate::demosaic::{DemosaicConfig, Demosaicer};
use crate::error::PipelineError;
use crate::frame::{FrameMeta, MosaicView};
use crate::fused::FusedRows;
use crate::isa::Isa;
use crate::model::adaptation::{
    AdaptationParams, AdaptationReport, AdaptationState, Class, GoalHistogram, Thresholds,
};
use crate::model::goal_stats::GoalCounter;
use crate::planes::{Plane, Rgbp};
use crate::radiance::{ExposureWindow, HdrMerger, Response};
use crate::render::{DisplayParams, Luminance, Output, RenderSettings, Renderer, View};

/// The sensor as the pipeline needs it (from the calibration's `[sensor]`).
#[derive(Debug, Clone, PartialEq)]
pub struct SensorParams {
    /// The camera response (linearisation per channel, saturation DN).
    pub response: Response,
    /// RGBP -> LMSR with the absolute scale.
    pub color: ColorTransform,
}

/// Where the viewer starts.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum StartState {
    /// Fully adapted to the first frame's own goal (a still's default: kappa = 1).
    #[default]
    AdaptedToGoal,
    /// Adapted to a uniform field of `y` cd/m^2 (and `r` scotopic cd/m^2, default the D65
    /// ratio).
    AdaptedTo { y: f64, r: Option<f64> },
    /// Explicit thresholds (cd/m^2, scotopic cd/m^2).
    Explicit(Thresholds),
}

/// Settings of a [`Pipeline`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PipelineSettings {
    /// Worker threads for every stage (1 = serial, no rayon, no allocation per frame).
    pub threads: usize,
    /// Exposures merged (the window's length; 1..=16).
    pub exposures: usize,
    /// Demosaicing (its `threads` is replaced by `threads`).
    pub demosaic: DemosaicConfig,
    pub adaptation: AdaptationParams,
    /// Rendering (its `threads` is replaced by `threads`).
    pub render: RenderSettings,
    pub start: StartState,
    /// Time the stages with `Instant` (see the module docs).
    pub measure_stages: bool,
    /// Instruction set of every stage that can choose one (demosaic, merge, statistics,
    /// render), overriding
    /// `demosaic.isa`; `None` keeps each stage's own (detected) choice. `mesopic bench --isa`.
    pub isa: Option<Isa>,
    /// Render video frames in the fused row pass (`fused.rs`: merge, counts and render per
    /// row, the goal and the tone mapper's analysis from the previous frame); `false` runs
    /// every frame in the two-pass order (each frame analysed before it is rendered, every
    /// stage timed on its own: `mesopic bench --two-pass`). The first frame is two-pass
    /// either way.
    pub fused: bool,
}

impl Default for PipelineSettings {
    fn default() -> Self {
        PipelineSettings {
            threads: 1,
            // A three-exposure bracket, the video case of the benchmarks.
            exposures: 3,
            demosaic: DemosaicConfig::default(),
            adaptation: AdaptationParams::default(),
            render: RenderSettings::default(),
            start: StartState::AdaptedToGoal,
            measure_stages: false,
            isa: None,
            fused: true,
        }
    }
}

/// Wall time of each stage of one frame, microseconds (0 unless `measure_stages`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageTimings {
    pub demosaic_us: f64,
    pub merge_us: f64,
    /// The goal histograms over the frame (the per-pixel part of the adaptation update).
    pub stats_us: f64,
    /// The adaptation step itself (goal from the histograms, thresholds advanced).
    pub adapt_us: f64,
    pub render_us: f64,
    /// The fused pass (merge, LMSR, goal counts and render, row by row); 0 on two-pass frames,
    /// whose `merge_us`, `stats_us` and `render_us` are 0 on fused frames.
    pub fused_us: f64,
    /// After a fused pass: the goal from its counts and the tone mapper's analysis of its
    /// samples, both for the next frame.
    pub analysis_us: f64,
    /// The fused pass's three parts: the time its threads spent in the merge rows (merge and
    /// RGBP -> LMSR), the goal count rows and the render rows, summed over the threads and
    /// divided by the thread count (each part's share of the pass's wall time when the
    /// threads are busy; the parts interleave row by row, so no clock sees them apart). 0 on
    /// two-pass frames.
    pub fused_parts_us: FusedParts,
}

/// The parts of a fused pass, microseconds (see [`StageTimings::fused_parts_us`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FusedParts {
    pub merge_us: f64,
    pub count_us: f64,
    pub render_us: f64,
}

/// What one frame did: small and `Copy`, for the tools' reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameReport {
    /// The newest exposure's sequence number.
    pub sequence: u64,
    /// Exposures merged.
    pub exposures: usize,
    /// The viewer's thresholds after this frame's step (cd/m^2, scotopic cd/m^2).
    pub state: Thresholds,
    /// The goal thresholds of this frame.
    pub goal: Thresholds,
    /// Pixels saturated in every exposure (rendered white).
    pub saturated_pixels: u64,
    /// Pixels with a positive rendered luminance.
    pub visible_pixels: u64,
    /// Mean kappa over the visible pixels.
    pub kappa_mean: f64,
    /// Every clamp the adaptation step applied so far.
    pub adaptation: AdaptationReport,
    pub timings: StageTimings,
}

/// The per-frame pipeline, sized once.
#[derive(Debug)]
pub struct Pipeline {
    width: usize,
    height: usize,
    settings: PipelineSettings,
    sensor: SensorParams,
    demosaicer: DemosaicerBox,
    spare: Rgbp<u16>,
    window: ExposureWindow,
    merger: HdrMerger,
    lmsr: Rgbp<f32>,
    mask: Plane<u8>,
    cones: GoalHistogram,
    rods: GoalHistogram,
    counter: GoalCounter,
    state: Option<AdaptationState>,
    last_timestamp_s: Option<f64>,
    renderer: Renderer,
    /// Shared (`Arc`) so that [`Pipeline::install`] can enter it while lending `self`.
    pool: Option<std::sync::Arc<rayon::ThreadPool>>,
    last_demosaic_us: f64,
    /// The fused pass's row buffers.
    fused: FusedRows,
    /// The goal counted on the last frame: the next fused frame renders with it.
    next_goal: Option<Thresholds>,
}

/// `Demosaicer` has no `Debug`; this wrapper gives the pipeline one.
struct DemosaicerBox(Demosaicer);

impl std::fmt::Debug for DemosaicerBox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Demosaicer")
            .field("config", self.0.config())
            .finish()
    }
}

fn us(t: Option<Instant>) -> f64 {
    t.map_or(0.0, |t| t.elapsed().as_secs_f64() * 1e6)
}

impl Pipeline {
    /// A pipeline for `width x height` mosaics with tile `cfa`.
    pub fn new(
        width: usize,
        height: usize,
        cfa: CfaTile,
        sensor: SensorParams,
        display: DisplayParams,
        settings: PipelineSettings,
    ) -> Result<Pipeline, PipelineError> {
        let threads = settings.threads;
        crate::radiance::bands::check_threads(threads)?;
        sensor.response.validate()?;
        sensor.color.validate()?;
        settings.adaptation.validate()?;
        let demosaicer = Demosaicer::in_caller_pool(
            width,
            height,
            cfa,
            DemosaicConfig {
                threads,
                isa: settings.isa.unwrap_or(settings.demosaic.isa),
                ..settings.demosaic
            },
        )?;
        let render = RenderSettings {
            threads,
            ..settings.render
        };
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("mesopic-pipeline-{i}"))
                    .build()
                    .map(std::sync::Arc::new)
                    .map_err(|e| PipelineError::value("threads", e.to_string()))?,
            )
        } else {
            None
        };
        let cones = GoalHistogram::new(&settings.adaptation, Class::Cones)?;
        let rods = GoalHistogram::new(&settings.adaptation, Class::Rods)?;
        let mut counter = GoalCounter::new(width, height, threads, &cones, &rods)?;
        let counter_rows = counter.rows_per_band();
        let mut renderer = Renderer::new(width, height, display, render)?;
        if let Some(isa) = settings.isa {
            counter = counter.with_isa(isa)?;
            renderer.set_isa(isa)?;
        }
        Ok(Pipeline {
            width,
            height,
            sensor,
            demosaicer: DemosaicerBox(demosaicer),
            spare: Rgbp::new(width, height),
            window: ExposureWindow::new(width, height, settings.exposures)?,
            merger: match settings.isa {
                Some(isa) => HdrMerger::new(threads)?.with_isa(isa)?,
                None => HdrMerger::new(threads)?,
            },
            lmsr: Rgbp::new(width, height),
            mask: Plane::new(width, height),
            cones,
            rods,
            counter,
            state: None,
            last_timestamp_s: None,
            renderer,
            pool,
            fused: FusedRows::new(width, height.div_ceil(counter_rows)),
            settings: PipelineSettings { render, ..settings },
            last_demosaic_us: 0.0,
            next_goal: None,
        })
    }

    /// Frame width.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Frame height.
    pub fn height(&self) -> usize {
        self.height
    }
    /// The settings in force.
    pub fn settings(&self) -> &PipelineSettings {
        &self.settings
    }
    /// The LMSR (model units) of the last two-pass frame: a still, the first frame, or any
    /// frame with `fused = false` (the fused pass keeps LMSR in row buffers only).
    pub fn lmsr(&self) -> &Rgbp<f32> {
        &self.lmsr
    }
    /// The photopic luminance `Y = l L + m M` (cd/m^2) of [`Pipeline::lmsr`], computed from its
    /// planes (the per-frame path has no Y plane: the goal counter and the renderer compute Y
    /// where they read it). Allocates the plane it returns: for dumps and tests, not per frame.
    pub fn luminance(&self) -> Plane<f32> {
        let k = self.sensor.color.photopic;
        let (w, h) = (self.width, self.height);
        let (l, m) = (self.lmsr.planes[0].data(), self.lmsr.planes[1].data());
        let data = l.iter().zip(m).map(|(&l, &m)| k.l * l + k.m * m).collect();
        // Cannot fail: w * h values.
        Plane::from_vec(w, h, data).unwrap_or_else(|| Plane::new(w, h))
    }
    /// The saturation mask of the last two-pass frame (bit c: channel c saturated in every
    /// exposure), as [`Pipeline::lmsr`].
    pub fn mask(&self) -> &Plane<u8> {
        &self.mask
    }
    /// The viewer's state (after the last render).
    pub fn state(&self) -> Option<&AdaptationState> {
        self.state.as_ref()
    }
    /// The renderer (display model, last frame's intermediate planes).
    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }
    /// Exposures in the window.
    pub fn exposures(&self) -> usize {
        self.window.len()
    }

    /// Forgets the exposures, the viewer's state (back to `settings.start`) and the tone
    /// mapper's temporal state.
    pub fn reset(&mut self) {
        self.window.clear();
        self.state = None;
        self.last_timestamp_s = None;
        self.next_goal = None;
        self.renderer.reset();
    }

    /// Demosaics `raw` and pushes it into the exposure window as the newest exposure.
    pub fn push_exposure(
        &mut self,
        raw: &MosaicView,
        meta: &FrameMeta,
    ) -> Result<(), PipelineError> {
        let (max_dn, r_max) = (
            raw.white_level() - raw.black_level(),
            self.sensor.response.max_dn,
        );
        if max_dn != r_max {
            return Err(PipelineError::value(
                "mosaic.white_level",
                format!(
                    "white - black = {max_dn} DN, but the camera response saturates at {r_max} DN"
                ),
            ));
        }
        meta.validate()?;
        let t = self.settings.measure_stages.then(Instant::now);
        match self.foreign_pool() {
            Some(pool) => pool.install(|| self.demosaicer.0.process(raw, &mut self.spare))?,
            None => self.demosaicer.0.process(raw, &mut self.spare)?,
        }
        // The demosaic caps every output sample at white - black (`demosaic/tests.rs` checks
        // it on every ISA and denoiser), which is the response's `max_dn` (checked above).
        self.window
            .push_swap_bounded(&mut self.spare, *meta, max_dn)?;
        self.last_demosaic_us = us(t);
        Ok(())
    }

    /// The pool, when there is one and this thread is not one of its workers (a call from
    /// here must enter it); `None` when the stages can run their bands right here.
    fn foreign_pool(&self) -> Option<std::sync::Arc<rayon::ThreadPool>> {
        self.pool
            .as_ref()
            .filter(|p| p.current_thread_index().is_none())
            .cloned()
    }

    /// Runs `f` on one of the pipeline's pool threads (on this thread when `threads == 1`).
    /// Every [`Pipeline::process`] inside `f` then starts its bands without handing the pool
    /// a job from outside, which is what allocates (see the module docs): run a whole frame
    /// loop inside this to allocate nothing per frame with several threads.
    pub fn install<R: Send>(&mut self, f: impl FnOnce(&mut Pipeline) -> R + Send) -> R {
        match self.foreign_pool() {
            Some(pool) => pool.install(|| f(self)),
            None => f(self),
        }
    }

    /// Merges the window, updates the goal and the viewer's state from the newest exposure's
    /// timestamp, and renders into `out` (interleaved RGB8, `3 * width * height` bytes).
    pub fn render(&mut self, out: &mut [u8]) -> Result<FrameReport, PipelineError> {
        let meta = *self
            .window
            .newest()
            .map(|(_, m)| m)
            .ok_or_else(|| PipelineError::value("exposure window", "no exposure pushed yet"))?;
        let need = 3 * self.width * self.height;
        if out.len() != need {
            return Err(PipelineError::geometry(
                "output",
                format!(
                    "{} bytes; a {}x{} RGB8 frame needs {need}",
                    out.len(),
                    self.width,
                    self.height
                ),
            ));
        }
        match self.foreign_pool() {
            Some(pool) => pool.install(|| self.render_inner(&meta, out)),
            None => self.render_inner(&meta, out),
        }
    }

    /// [`Pipeline::push_exposure`] then [`Pipeline::render`].
    pub fn process(
        &mut self,
        raw: &MosaicView,
        meta: &FrameMeta,
        out: &mut [u8],
    ) -> Result<FrameReport, PipelineError> {
        // One entry into the pool for both halves of the frame.
        self.install(|p| {
            p.push_exposure(raw, meta)?;
            p.render(out)
        })
    }

    /// Merges the window into relative RGBP radiance (for `--dump-rgbp`; not on the per-frame
    /// path). `out` must have the frame's size.
    pub fn merged_rgbp(&self, out: &mut Rgbp<f32>) -> Result<(), PipelineError> {
        let mut mask = Plane::new(self.width, self.height);
        self.merger
            .merge(&self.window, &self.sensor.response, out, &mut mask)?;
        // Absolute RGBP: the same scale that LMSR gets.
        let s = self.sensor.color.scale;
        for p in &mut out.planes {
            p.data_mut().iter_mut().for_each(|v| *v *= s);
        }
        Ok(())
    }

    fn render_inner(
        &mut self,
        meta: &FrameMeta,
        out: &mut [u8],
    ) -> Result<FrameReport, PipelineError> {
        match self.next_goal {
            Some(goal) if self.settings.fused && self.renderer.rows_ready() => {
                self.render_fused(meta, goal, out)
            }
            _ => self.render_two_pass(meta, out),
        }
    }

    /// The viewer's step to the frame's timestamp toward `goal` (starting from
    /// `settings.start` on the first frame): the thresholds now, the clamp report and the
    /// time since the previous frame.
    fn advance(
        &mut self,
        goal: Thresholds,
        meta: &FrameMeta,
    ) -> Result<(Thresholds, AdaptationReport, Option<f64>), PipelineError> {
        let p = &self.settings.adaptation;
        let ts = meta.timestamp_ns as f64 * 1e-9;
        let state = match self.state.as_mut() {
            Some(s) => s,
            None => {
                let s = match self.settings.start {
                    StartState::AdaptedToGoal => {
                        AdaptationState::explicit(p, goal.cones, goal.rods)?
                    }
                    StartState::AdaptedTo { y, r } => AdaptationState::adapted_to(p, y, r)?,
                    StartState::Explicit(t) => AdaptationState::explicit(p, t.cones, t.rods)?,
                };
                self.state.insert(s)
            }
        };
        state.advance_to(p, goal, ts);
        let dt = self.last_timestamp_s.map(|prev| (ts - prev).max(0.0));
        self.last_timestamp_s = Some(ts);
        Ok((state.thresholds(), state.report, dt))
    }

    /// The fused pass (`fused.rs`) with the previous frame's `goal` and tone analysis.
    fn render_fused(
        &mut self,
        meta: &FrameMeta,
        goal: Thresholds,
        out: &mut [u8],
    ) -> Result<FrameReport, PipelineError> {
        let timed = self.settings.measure_stages;
        let t = timed.then(Instant::now);
        let (now, adaptation, dt) = self.advance(goal, meta)?;
        let adapt_us = us(t);

        let t = timed.then(Instant::now);
        let weights = self.sensor.color.photopic;
        let rows = self.counter.rows_per_band();
        let merge = self
            .merger
            .rows(&self.window, &self.sensor.response, &self.sensor.color)?;
        let exposures = merge.exposures();
        let view = View { now, goal };
        let Some((render, parts)) = self.renderer.begin_rows(&view, weights, rows)? else {
            return Err(PipelineError::value(
                "fused pass",
                "the renderer cannot render rows (checked by rows_ready)",
            ));
        };
        let counts = self.counter.bands(&self.cones, &self.rods)?;
        let totals = self.fused.run(
            &merge,
            &render,
            counts,
            parts,
            weights,
            self.height,
            rows,
            self.settings.threads,
            timed,
            out,
        );
        let fused_us = us(t);
        let share = |ns: u64| ns as f64 * 1e-3 / self.settings.threads as f64;
        let fused_parts_us = FusedParts {
            merge_us: share(totals.part_ns[0]),
            count_us: share(totals.part_ns[1]),
            render_us: share(totals.part_ns[2]),
        };

        let t = timed.then(Instant::now);
        self.counter.finish(&mut self.cones, &mut self.rods)?;
        self.next_goal = Some(Thresholds {
            cones: self.cones.goal(),
            rods: self.rods.goal(),
        });
        self.renderer.end_rows(totals.stats, dt);
        let analysis_us = us(t);
        Ok(FrameReport {
            sequence: meta.sequence,
            exposures,
            state: now,
            goal,
            saturated_pixels: totals.saturated,
            visible_pixels: totals.visible,
            kappa_mean: if totals.visible > 0 {
                totals.kappa_sum / totals.visible as f64
            } else {
                0.0
            },
            adaptation,
            timings: StageTimings {
                demosaic_us: self.last_demosaic_us,
                adapt_us,
                fused_us,
                analysis_us,
                fused_parts_us,
                ..StageTimings::default()
            },
        })
    }

    /// Merge, counts, adaptation step and the two-pass render, each over the whole frame.
    fn render_two_pass(
        &mut self,
        meta: &FrameMeta,
        out: &mut [u8],
    ) -> Result<FrameReport, PipelineError> {
        let timed = self.settings.measure_stages;
        let t = timed.then(Instant::now);
        // No Y plane: the goal counter and the renderer compute Y = l L + m M where they read
        // L and M, which saves writing and reading a frame-sized f32 plane (docs/perf.md).
        let merge = self.merger.merge_lmsr_without_y(
            &self.window,
            &self.sensor.response,
            &self.sensor.color,
            &mut self.lmsr,
            &mut self.mask,
        )?;
        let merge_us = us(t);

        let t = timed.then(Instant::now);
        self.counter.count_lm(
            &self.lmsr,
            self.sensor.color.photopic,
            &self.mask,
            &mut self.cones,
            &mut self.rods,
        )?;
        let stats_us = us(t);
        let t = timed.then(Instant::now);
        let goal = Thresholds {
            cones: self.cones.goal(),
            rods: self.rods.goal(),
        };
        // The next fused frame renders with this frame's goal.
        self.next_goal = Some(goal);
        let (now, adaptation, dt) = self.advance(goal, meta)?;
        let adapt_us = us(t);

        let t = timed.then(Instant::now);
        let view = View { now, goal };
        let rep = self.renderer.render_with(
            &self.lmsr,
            Luminance::FromLm(self.sensor.color.photopic),
            &self.mask,
            &view,
            dt,
            Output::Rgb8(out),
        )?;
        let render_us = us(t);
        Ok(FrameReport {
            sequence: meta.sequence,
            exposures: merge.exposures,
            state: now,
            goal,
            saturated_pixels: merge.saturated_pixels as u64,
            visible_pixels: rep.visible_pixels,
            kappa_mean: rep.kappa_mean,
            adaptation,
            timings: StageTimings {
                demosaic_us: self.last_demosaic_us,
                merge_us,
                stats_us,
                adapt_us,
                render_us,
                ..StageTimings::default()
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::color::Mat4;

    /// A flat RGBP scene through the identity sensor: every colour site `c` DN, P sites `p`.
    fn mosaic(w: usize, h: usize, c: u16, p: u16) -> Vec<u16> {
        let tile = CfaTile::default();
        (0..w * h)
            .map(|i| {
                if tile.channel_at(i % w, i / w) == crate::cfa::Channel::P {
                    p
                } else {
                    c
                }
            })
            .collect()
    }

    fn pipeline(start: StartState) -> Pipeline {
        let sensor = SensorParams {
            response: Response::linear(4095).unwrap(),
            color: ColorTransform::new(Mat4::IDENTITY, 1.0).unwrap(),
        };
        let settings = PipelineSettings {
            start,
            exposures: 2,
            ..PipelineSettings::default()
        };
        Pipeline::new(
            16,
            8,
            CfaTile::default(),
            sensor,
            DisplayParams::default(),
            settings,
        )
        .unwrap()
    }

    fn meta(seq: u64, t_s: f64, exposure_s: f64) -> FrameMeta {
        FrameMeta {
            sequence: seq,
            timestamp_ns: (t_s * 1e9) as u64,
            exposure_s,
            analogue_gain: 1.0,
        }
    }

    #[test]
    fn a_still_is_rendered_adapted_to_its_own_goal() {
        let (w, h) = (16, 8);
        // A consistent bracket: 500 / 1000 DN at 10 ms, 2000 / 4000 DN at 40 ms.
        let (short, long) = (mosaic(w, h, 500, 1000), mosaic(w, h, 2000, 4000));
        let mut p = pipeline(StartState::AdaptedToGoal);
        let mut out = vec![0u8; 3 * w * h];
        let v = MosaicView::packed(&short, w, h, 12).unwrap();
        p.push_exposure(&v, &meta(0, 0.0, 0.01)).unwrap();
        let v = MosaicView::packed(&long, w, h, 12).unwrap();
        let rep = p.process(&v, &meta(1, 0.0, 0.04), &mut out).unwrap();
        assert_eq!(rep.exposures, 2);
        assert_eq!(rep.state, rep.goal);
        assert!((rep.kappa_mean - 1.0).abs() < 1e-9);
        assert_eq!(rep.saturated_pixels, 0);
        // Identity sensor: L = M = S = 5e4 DN/s, R = P = 1e5, so Y = (0.689903 + 0.348322)
        // 5e4 = 51911 and the goal is Y / sqrt(1600) = 1297.8 cd/m^2.
        let y = (0.689903 + 0.348322) * 5e4;
        assert!(
            (rep.goal.cones / (y / 40.0) - 1.0).abs() < 0.02,
            "{:?}",
            rep.goal
        );
        // The merged planes are there for the dumps.
        assert!((p.luminance().data()[0] / y as f32 - 1.0).abs() < 1e-3);
        let mut rgbp = Rgbp::new(w, h);
        p.merged_rgbp(&mut rgbp).unwrap();
        assert!((rgbp.planes[3].data()[5] / 1e5 - 1.0).abs() < 1e-3);
    }

    #[test]
    fn a_viewer_adapted_to_daylight_sees_a_dim_scene_darker_until_adapted() {
        let (w, h) = (16, 8);
        let raw = mosaic(w, h, 400, 800);
        let view = MosaicView::packed(&raw, w, h, 12).unwrap();
        // Identity sensor at 1 s: Y ~ 415 "cd/m^2"; start adapted to 1e6 cd/m^2.
        let mut p = pipeline(StartState::AdaptedTo { y: 1e6, r: None });
        let mut out = vec![0u8; 3 * w * h];
        let mut first = None;
        let mut last = 0.0;
        for f in 0..200u64 {
            let exposure = if f % 2 == 0 { 1.0 } else { 0.5 };
            let rep = p
                .process(&view, &meta(f, f as f64 * 10.0, exposure), &mut out)
                .unwrap();
            first.get_or_insert(rep.kappa_mean);
            last = rep.kappa_mean;
            assert!(rep.state.cones >= rep.goal.cones * 0.999);
        }
        let first = first.unwrap();
        assert!(first < 0.5, "{first}");
        assert!((last - 1.0).abs() < 0.01, "{last}");
    }

    /// A 64x40 mosaic with a bright window and a gradient (a frame with structure for the
    /// tone mapper), scaled by `gain`.
    fn textured(w: usize, h: usize, gain: f64) -> Vec<u16> {
        let tile = CfaTile::default();
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let base = 40.0 + 30.0 * x as f64 + if x > 40 && y < 16 { 2500.0 } else { 0.0 };
                let p = if tile.channel_at(x, y) == crate::cfa::Channel::P {
                    2.0
                } else {
                    1.0
                };
                (base * p * gain).min(4095.0) as u16
            })
            .collect()
    }

    #[test]
    fn fused_frames_render_with_the_previous_frames_goal() {
        // The same frames through a fused and a two-pass pipeline. The first frame is two-pass
        // in both, so the reports agree; from then on the fused frame t renders with (and its
        // viewer steps toward) the goal the two-pass pipeline counted on frame t - 1, bit for
        // bit (the fused rows count the same samples), and the picture differs only by that
        // lag: the static frames before the 8x step down at frame 6 are the same bytes (the
        // same goal and tone analysis), frame 6 is rendered with the bright frame's goal and
        // grid (measured: a mean difference of 67 codes), and the tone mapper's temporal
        // filters then bring the two back together (7.0, 5.7, 4.6 codes).
        let (w, h) = (64, 40);
        let make = |fused: bool, threads: usize| {
            let sensor = SensorParams {
                response: Response::linear(4095).unwrap(),
                color: ColorTransform::new(Mat4::IDENTITY, 1.0).unwrap(),
            };
            let settings = PipelineSettings {
                start: StartState::AdaptedTo { y: 1e4, r: None },
                // One exposure a frame: no window-filling transient in the first frames.
                exposures: 1,
                threads,
                fused,
                ..PipelineSettings::default()
            };
            Pipeline::new(
                w,
                h,
                CfaTile::default(),
                sensor,
                DisplayParams::default(),
                settings,
            )
            .unwrap()
        };
        let frames: Vec<Vec<u16>> = (0..10)
            .map(|f| textured(w, h, if f < 6 { 1.0 } else { 0.125 }))
            .collect();
        for threads in [1, 2] {
            let (mut a, mut b) = (make(true, threads), make(false, threads));
            let (mut oa, mut ob) = (vec![0u8; 3 * w * h], vec![0u8; 3 * w * h]);
            let (mut prev_goal, mut prev_diff) = (None, f64::INFINITY);
            for (f, raw) in frames.iter().enumerate() {
                let v = MosaicView::packed(raw, w, h, 12).unwrap();
                let m = meta(f as u64, f as f64 * 0.1, 0.01);
                let ra = a.process(&v, &m, &mut oa).unwrap();
                let rb = b.process(&v, &m, &mut ob).unwrap();
                if f == 0 {
                    assert_eq!(ra, rb, "the first frame is two-pass in both");
                } else {
                    assert_eq!(Some(ra.goal), prev_goal, "frame {f}: the lagged goal");
                    assert!(ra.timings.merge_us == 0.0 && ra.exposures == rb.exposures);
                    assert_eq!(ra.saturated_pixels, rb.saturated_pixels);
                    let diff = oa
                        .iter()
                        .zip(&ob)
                        .map(|(&x, &y)| u64::from(x.abs_diff(y)))
                        .sum::<u64>() as f64
                        / oa.len() as f64;
                    if f < 6 {
                        assert!(diff < 0.5, "frame {f}: mean |difference| {diff}");
                    }
                    if f == 6 {
                        assert!(diff > 2.0, "frame {f}: the step shows one frame late");
                    }
                    if f > 6 {
                        // The tone mapper's temporal filters then converge again.
                        assert!(diff < prev_diff, "frame {f}: {diff} after {prev_diff}");
                    }
                    prev_diff = diff;
                }
                prev_goal = Some(rb.goal);
            }
        }
    }

    #[test]
    fn bad_input_is_an_error_value() {
        let (w, h) = (16, 8);
        let mut p = pipeline(StartState::AdaptedToGoal);
        let mut out = vec![0u8; 3 * w * h];
        // Nothing pushed yet.
        assert!(p.render(&mut out).is_err());
        let raw = mosaic(w, h, 1, 2);
        // A mosaic of another size.
        let small = MosaicView::packed(&raw[..w * 4], w, 4, 12).unwrap();
        assert!(p.push_exposure(&small, &meta(0, 0.0, 0.01)).is_err());
        // Levels that disagree with the response.
        let other = MosaicView::packed(&raw, w, h, 16).unwrap();
        assert!(p.push_exposure(&other, &meta(0, 0.0, 0.01)).is_err());
        // Duplicate exposure and zero exposure.
        let v = MosaicView::packed(&raw, w, h, 12).unwrap();
        p.push_exposure(&v, &meta(0, 0.0, 0.01)).unwrap();
        assert!(p.push_exposure(&v, &meta(1, 0.0, 0.01)).is_err());
        assert!(p.push_exposure(&v, &meta(2, 0.0, 0.0)).is_err());
        // Short output.
        assert!(p.render(&mut out[..10]).is_err());
    }
}
