//! The fused frame pass: the HDR merge fused with RGBP -> LMSR, the goal counts and the
//! whole render (Algorithm 1 at `l(inf)` and `l(t)`, kappa, the tone mapper's gains, RGB8),
//! row by row in band-local buffers, so that a row's LMSR goes from the merge to the counter
//! and the renderer while it is in L1 and the frame's LMSR planes are never written or read
//! (issue 7: "fusing stages into row bands that stay in cache").
//!
//! What makes it possible is a one-frame lag in the two whole-frame analyses, the
//! control-loop split architecture.md takes from libcamera's IPA (per-frame kernels produce
//! statistics; the slow loops consume them for the next frame):
//! - the goal thresholds `l(inf)` that frame `t` is rendered with (and that the viewer's state
//!   advances toward) are counted on frame `t - 1`; frame `t`'s counts become frame `t + 1`'s
//!   goal. Adaptation takes seconds to minutes (the fastest rate, light adaptation of the
//!   cones, is 0.0091 per second in log units), so one frame interval (33 ms at 30 fps)
//!   moves the state by under 3e-4 of a step: invisible;
//! - the tone mapper (Durand's bilateral grid and its temporal anchors) slices frame `t` with
//!   the analysis of frame `t - 1`'s samples; frame `t`'s samples (kept by the same rows) are
//!   analysed after the pass for frame `t + 1`. The grid is coarse in space (cells of the
//!   spatial sigma, 2% of the image size) and exact in range (each pixel slices it at its own
//!   log luminance), so an edge that moves by less than a cell per frame keeps its base; a
//!   faster pan lags the base by one frame (`docs/model.md`, "The fused pass").
//!
//! The first frame after [`crate::pipeline::Pipeline::new`] or `reset` (no analysis yet), a
//! grey-world white balance (its gains need the whole frame before the first row) and
//! pipelines built with `fused = false` take the two-pass path instead, which analyses each
//! frame before rendering it (a still's path). The fused pass gives the two-pass renderer's
//! bytes when both render with the same analysis (`pipeline.rs` tests).

use crate::color::PhotopicWeights;
use crate::model::goal_stats::CountBand;
use crate::radiance::bands;
use crate::radiance::merge::{MergeRows, MergeScratch};
use crate::render::{RenderRows, RowBand, ToneStats};
use std::time::Instant;

/// One band's row buffers: the merged L, M, S, R of one row and its saturation mask.
#[derive(Debug)]
struct RowBuf {
    lmsr: [Vec<f32>; 4],
    mask: Vec<u8>,
    merge: Box<MergeScratch>,
}

/// The fused pass's buffers, made once: per band, one row of L, M, S, R and mask (17 bytes
/// per pixel of a row) and the merge's 36 KiB chunk scratch.
#[derive(Debug)]
pub(crate) struct FusedRows {
    width: usize,
    bands: Vec<RowBuf>,
}

/// What a fused pass counted over the frame.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Totals {
    /// Pixels saturated in every exposure (the merge's count).
    pub(crate) saturated: u64,
    /// Pixels with a positive rendered luminance, and their kappa sum.
    pub(crate) visible: u64,
    pub(crate) kappa_sum: f64,
    /// The tone samples' statistics, for the analysis of the next frame.
    pub(crate) stats: ToneStats,
    /// Nanoseconds the threads spent in the merge, count and render rows, summed over the
    /// bands (0 unless the pass was timed).
    pub(crate) part_ns: [u64; 3],
}

/// One band of the pass.
struct Job<'a, 'b> {
    rows: std::ops::Range<usize>,
    buf: &'a mut RowBuf,
    count: CountBand<'b>,
    render: RowBand<'b>,
    out: &'a mut [u8],
    saturated: usize,
    /// Nanoseconds in the merge, count and render rows (when timed).
    part_ns: [u64; 3],
}

/// Adds the time since `*t` to `acc` and restarts `*t` (nothing when the pass is not timed).
/// Why per row: the three parts interleave row by row; a clock read is about 25 ns (the TSC
/// through the vDSO), so three a row cost under 0.1 ns per pixel of a 1320-pixel row.
#[inline(always)]
fn lap(t: &mut Option<Instant>, acc: &mut u64) {
    if let Some(t0) = t {
        let now = Instant::now();
        *acc += now.duration_since(*t0).as_nanos() as u64;
        *t0 = now;
    }
}

impl FusedRows {
    /// Row buffers for `width`-pixel rows and up to `bands` bands.
    pub(crate) fn new(width: usize, bands: usize) -> FusedRows {
        FusedRows {
            width,
            bands: (0..bands.max(1))
                .map(|_| RowBuf {
                    lmsr: std::array::from_fn(|_| vec![0.0; width]),
                    mask: vec![0; width],
                    merge: MergeScratch::boxed(),
                })
                .collect(),
        }
    }

    /// Runs the pass over a `height`-row frame in bands of `rows_per_band` rows (`counts` and
    /// `parts` lent for the same bands), writing interleaved RGB8 into `out`; `timed`: also
    /// time the three parts of each row ([`Totals::part_ns`]).
    // Not inlined: once per frame, and `tools/bench/callgrind.sh` reports the pass by it.
    #[inline(never)]
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn run(
        &mut self,
        merge: &MergeRows<'_>,
        render: &RenderRows<'_>,
        counts: heapless::Vec<CountBand<'_>, { bands::MAX_BANDS }>,
        parts: heapless::Vec<RowBand<'_>, { bands::MAX_BANDS }>,
        weights: PhotopicWeights,
        height: usize,
        rows_per_band: usize,
        threads: usize,
        timed: bool,
        out: &mut [u8],
    ) -> Totals {
        let w = self.width;
        let mut jobs: heapless::Vec<Job<'_, '_>, { bands::MAX_BANDS }> = heapless::Vec::new();
        for (i, (((buf, count), render), out)) in self
            .bands
            .iter_mut()
            .zip(counts)
            .zip(parts)
            .zip(out.chunks_mut(3 * w * rows_per_band))
            .enumerate()
        {
            let y0 = i * rows_per_band;
            // Cannot fail: at most MAX_BANDS counts.
            let _ = jobs.push(Job {
                rows: y0..(y0 + rows_per_band).min(height),
                buf,
                count,
                render,
                out,
                saturated: 0,
                part_ns: [0; 3],
            });
        }
        bands::run(&mut jobs, threads, |job| {
            let y0 = job.rows.start;
            let mut clock = timed.then(Instant::now);
            for yy in job.rows.clone() {
                let RowBuf {
                    lmsr,
                    mask,
                    merge: scratch,
                } = &mut *job.buf;
                let [l, m, s, r] = lmsr;
                let out = [&mut l[..], &mut m[..], &mut s[..], &mut r[..]];
                job.saturated += merge.row(yy, out, mask, scratch);
                lap(&mut clock, &mut job.part_ns[0]);
                job.count.row(yy, l, m, weights, r, mask);
                lap(&mut clock, &mut job.part_ns[1]);
                let o = (yy - y0) * 3 * w..(yy - y0 + 1) * 3 * w;
                render.row(&mut job.render, yy, [l, m, s, r], mask, &mut job.out[o]);
                lap(&mut clock, &mut job.part_ns[2]);
            }
        });
        let mut t = Totals::default();
        for j in &jobs {
            t.saturated += j.saturated as u64;
            t.visible += j.render.acc.visible;
            t.kappa_sum += j.render.acc.kappa_sum;
            t.stats.merge(&j.render.stats);
            for (a, b) in t.part_ns.iter_mut().zip(j.part_ns) {
                *a += b;
            }
        }
        t
    }
}
