//! RGBP demosaicing (paper section 3.1; model.md section 1).
//!
//! [`Demosaicer`] turns a raw [`MosaicView`] into four full-resolution planes R, G, B, P (sensor
//! DN with the black level subtracted), with one of two methods:
//! - [`Method::Paper`], the paper's steps 1-5: `P_high = b(m_P(I))`, `C_low = b(m_c(I))`,
//!   denoise, `P_c,low = b(m_c(P_high))`, `C_high = P_high / P_c,low * C_low`;
//! - [`Method::Bilinear`], Kumar et al. 2009 as the paper describes it: `C_low` as the colour
//!   planes, no ratio restore (the "before" of comparisons).
//!
//! and one of three denoisers ([`Denoise`]): the default impulse filter on the raw mosaic
//! (keeps 1-3 px detail), the paper's exact 7x7 median of each interpolated plane, or none.
//!
//! All arithmetic is integer (u16 samples, integer sums, some kept as exact whole numbers in
//! f32 lanes) except the normalisation by an f32 reciprocal and the ratio, which are IEEE f32
//! with one rounding rule, so the output is bit-identical on x86_64 and aarch64. [`Demosaicer::new`] makes every buffer;
//! [`Demosaicer::process`] writes into the caller's planes and allocates nothing (with
//! `threads == 1`; see [`DemosaicConfig::threads`]).
//!
//! The default method (the paper's, without the median) runs band by band (filter, P_high,
//! then the three colour restores of a few dozen rows), so the intermediate planes are read
//! back from cache, and each kernel's ring of rows goes on from where the band above left it.
//! On one thread the bands cover the frame; with more, the frame is split into one run of rows
//! per thread, each taken band by band like the frame on one thread, with its own rings and its
//! own copies of the filtered mosaic's and P_high's rows within reach above and below its run
//! (computed again: 6 reach rows per run boundary), its own rows written straight into the
//! shared planes (the row views of `rows.rs`). The staged methods (bilinear, the median) run
//! each stage over all bands, in parallel with more threads, before the next.

mod impulse;
mod interp;
pub mod layout;
pub mod median;
mod ratio;
pub mod reference;
mod rows;
mod simd;

use crate::cfa::{CfaTile, Channel};
use crate::error::PipelineError;
use crate::frame::MosaicView;
use crate::isa::Isa;
use crate::planes::{Plane, Rgbp};
use impulse::{impulse_rows, ImpulseRows, ImpulseScratch};
use interp::{normconv_rows, restore_rows, ClassRows, InterpScratch};
use layout::Layout;
use median::{median7_rows, Median7Scratch};
use rayon::prelude::*;
use rows::{Rows, RowsMut};
use std::ops::Range;
use std::str::FromStr;

/// The interpolation method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// The paper's steps 1-5 (ratio restore of colour from P).
    #[default]
    Paper,
    /// Kumar et al. 2009: bilinear colour, no ratio restore.
    Bilinear,
}

impl FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Method::Paper),
            "bilinear" => Ok(Method::Bilinear),
            _ => Err(format!("unknown method {s:?}; expected paper or bilinear")),
        }
    }
}

/// The denoiser (paper step 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Denoise {
    /// Clamp each raw sample to the range of its nearest same-colour neighbours: removes
    /// impulses (hot and dead pixels, salt-and-pepper) and keeps fine detail.
    #[default]
    Impulse,
    /// The paper's exact 7x7 median of each interpolated plane.
    Median7,
    /// No denoising.
    None,
}

impl FromStr for Denoise {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "impulse" | "default" => Ok(Denoise::Impulse),
            "median7" => Ok(Denoise::Median7),
            "none" => Ok(Denoise::None),
            _ => Err(format!(
                "unknown denoise {s:?}; expected impulse (the default), median7 or none"
            )),
        }
    }
}

/// Settings of a [`Demosaicer`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DemosaicConfig {
    pub method: Method,
    pub denoise: Denoise,
    /// Kernels' instruction set; [`Isa::Scalar`] runs the per-pixel reference kernels.
    pub isa: Isa,
    /// Worker threads: 1 runs serially on the caller's thread (no allocation at all per frame);
    /// more runs row bands on a rayon pool owned by the demosaicer.
    pub threads: usize,
    /// Below this many DN, `P_c,low` is dark noise and the ratio restore is skipped (model.md:
    /// "guard the division"). 2 DN is about the read noise of a 12-bit machine-vision sensor.
    pub ratio_floor: u16,
}

impl Default for DemosaicConfig {
    fn default() -> Self {
        DemosaicConfig {
            method: Method::Paper,
            denoise: Denoise::Impulse,
            isa: Isa::detect(),
            threads: 1,
            ratio_floor: 2,
        }
    }
}

/// One worker's share: a range of output rows and its scratch.
struct Band {
    rows: Range<usize>,
    interp: InterpScratch,
    median: Median7Scratch,
    impulse: ImpulseScratch,
    p_c_low: Vec<u16>,
}

/// Rows per band: the fused method makes a band's rows of the filtered mosaic and P_high
/// (2 x 64 x 2 B per column, 340 KB at 1320 columns) just before the three colour passes that
/// read them, which keeps them in L2; the staged methods' bands on more threads give rayon a
/// dozen pieces of a 736-row frame to balance two to eight cores, and a band's halo (up to
/// 2 x 3 rows of horizontal sums, the median's 6) stays under 10%.
const BAND_ROWS: usize = 64;

/// Rows per band of the fused method with more than one run: two threads' bands (filtered
/// mosaic and P_high rows, 0.3 MB at 1920 columns and 32 rows) and rings (0.4 MB each) then
/// share the last level; in callgrind's model of one 2 MiB last level, 64-row bands raised the
/// 1080p frame's memory traffic on two threads from 32.4 to 40.4 MB (16 rows: 32.0).
const RUN_BAND_ROWS: usize = 32;

/// Runs of the fused method per thread: one, the fewest halos (each run computes again the
/// 4 x reach rows of the filtered mosaic and 2 x reach rows of P_high around it).
const RUNS_PER_THREAD: usize = 1;

/// One run of the fused method: a span of output rows that one thread takes band by band
/// (the serial algorithm on a part of the frame), with its own resuming scratch and its own
/// copies of the rows of the filtered mosaic (`2 reach` rows each side) and of P_high (`reach`)
/// that it needs from around its span; its own rows go straight into the shared planes.
struct Run {
    rows: Range<usize>,
    /// [`BAND_ROWS`] for a single run, else [`RUN_BAND_ROWS`].
    band_rows: usize,
    /// The scratch of each class (by channel index): each goes on from the horizontal sums
    /// the band above left in its ring.
    interp: Vec<InterpScratch>,
    /// The impulse filter's scratch (it goes on from the rows the band above left).
    impulse: ImpulseScratch,
    raw_above: Vec<u16>,
    raw_below: Vec<u16>,
    p_above: Vec<u16>,
    p_below: Vec<u16>,
}

impl Run {
    fn new(
        rows: Range<usize>,
        width: usize,
        height: usize,
        layout: &Layout,
        impulse: &ImpulseRows,
    ) -> Run {
        let reach = layout.max_reach();
        let above = |n: usize| vec![0; rows.start.min(n) * width];
        let below = |n: usize| vec![0; (height - rows.end).min(n) * width];
        let resuming = |_| InterpScratch::resuming(width, reach);
        Run {
            interp: (0..Channel::ALL.len()).map(resuming).collect(),
            impulse: ImpulseScratch::resuming(impulse),
            raw_above: above(2 * reach),
            raw_below: below(2 * reach),
            p_above: above(reach),
            p_below: below(reach),
            band_rows: if rows.len() == height {
                BAND_ROWS
            } else {
                RUN_BAND_ROWS
            },
            rows,
        }
    }
}

/// What every run of one frame of the fused method reads.
struct FusedFrame<'a> {
    cfg: DemosaicConfig,
    layout: &'a Layout,
    phases: &'a ClassRows,
    impulse: &'a ImpulseRows,
    mosaic: &'a MosaicView<'a>,
    max: u16,
    filter: bool,
    width: usize,
    height: usize,
}

impl FusedFrame<'_> {
    /// Runs `run` band by band: `raw` and `out` (R, G, B, P) are the run's rows of the filtered
    /// mosaic and of the output planes.
    fn run(&self, run: &mut Run, raw: &mut [u16], out: [&mut [u16]; 4]) {
        let (cfg, layout, phases, max) = (self.cfg, self.layout, self.phases, self.max);
        let (w, h, reach) = (self.width, self.height, layout.max_reach());
        let Run {
            rows,
            band_rows,
            interp,
            impulse: ring,
            raw_above,
            raw_below,
            p_above,
            p_below,
        } = run;
        let rows = rows.clone();
        let [r, g, b, p] = out;
        // A new frame: the rings' sums are of the last one.
        interp.iter_mut().for_each(InterpScratch::forget);
        ring.forget();
        let mut raw = RowsMut::new(w, h, rows.clone(), 2 * reach, raw_above, raw, raw_below);
        let mut p = RowsMut::new(w, h, rows.clone(), reach, p_above, p, p_below);
        let (mut raw_done, mut p_done) = (raw.first(), p.first());
        for y0 in rows.clone().step_by(*band_rows) {
            let band = y0..(y0 + *band_rows).min(rows.end);
            let p_end = (band.end + reach).min(h);
            let raw_end = (p_end + reach).min(h);
            raw.fill(raw_done..raw_end, |span, out| {
                let (m, table) = (self.mosaic, self.impulse);
                impulse_rows(cfg.isa, m, layout, table, self.filter, span, out, ring);
            });
            raw_done = raw_end;
            let raw = raw.rows();
            p.fill(p_done..p_end, |span, out| {
                let scratch = &mut interp[Channel::P.index()];
                let c = Channel::P;
                normconv_rows(
                    cfg.isa, layout, phases, c, raw, max, span, true, out, scratch,
                );
            });
            p_done = p_end;
            let p = p.rows();
            let own = (band.start - rows.start) * w..(band.end - rows.start) * w;
            for (c, plane) in [
                (Channel::R, &mut *r),
                (Channel::G, &mut *g),
                (Channel::B, &mut *b),
            ] {
                let out = &mut plane[own.clone()];
                let (span, floor) = (band.clone(), cfg.ratio_floor);
                let scratch = &mut interp[c.index()];
                restore_rows(
                    cfg.isa, layout, phases, c, raw, p, span, floor, max, out, scratch,
                );
            }
        }
    }
}

/// The demosaic stage, sized for one geometry and tile, owning all of its scratch.
pub struct Demosaicer {
    width: usize,
    height: usize,
    config: DemosaicConfig,
    layout: Layout,
    phases: ClassRows,
    impulse: ImpulseRows,
    /// The black-subtracted, impulse-filtered mosaic.
    raw: Plane<u16>,
    /// Interpolated planes before the median (only with [`Denoise::Median7`]).
    pre_median: Option<Rgbp<u16>>,
    /// The staged methods' bands (empty for the fused method).
    bands: Vec<Band>,
    /// The fused method's runs of rows, one per thread (empty for the staged methods).
    runs: Vec<Run>,
    pool: Option<rayon::ThreadPool>,
}

impl Demosaicer {
    /// Builds a demosaicer for `width x height` mosaics with tile `cfa`. The size must be a whole
    /// number of tiles; an unsupported `config.isa` is an error.
    pub fn new(
        width: usize,
        height: usize,
        cfa: CfaTile,
        config: DemosaicConfig,
    ) -> Result<Demosaicer, PipelineError> {
        Demosaicer::build(width, height, cfa, config, true)
    }

    /// A demosaicer without a pool of its own: with `threads > 1` its bands run in whatever
    /// rayon pool [`Demosaicer::process`] is called from (the [`crate::pipeline::Pipeline`]'s, so the
    /// whole frame uses one pool and one job injection).
    pub(crate) fn in_caller_pool(
        width: usize,
        height: usize,
        cfa: CfaTile,
        config: DemosaicConfig,
    ) -> Result<Demosaicer, PipelineError> {
        Demosaicer::build(width, height, cfa, config, false)
    }

    fn build(
        width: usize,
        height: usize,
        cfa: CfaTile,
        config: DemosaicConfig,
        own_pool: bool,
    ) -> Result<Demosaicer, PipelineError> {
        let n = cfa.size();
        if width == 0 || height == 0 {
            return Err(PipelineError::geometry(
                "size",
                format!("{width}x{height} is empty"),
            ));
        }
        if !width.is_multiple_of(n) || !height.is_multiple_of(n) {
            return Err(PipelineError::geometry(
                "size",
                format!(
                    "{width}x{height} is not a whole number of {n}x{n} CFA tiles \
                     (both sides must be multiples of {n})"
                ),
            ));
        }
        if !config.isa.is_supported() {
            return Err(PipelineError::value(
                "isa",
                format!("{} is not supported by this CPU", config.isa),
            ));
        }
        let threads = config.threads.max(1);
        let layout = Layout::new(cfa)?;
        let impulse = ImpulseRows::new(&layout, width);
        let fused = config.method == Method::Paper && config.denoise != Denoise::Median7;
        // The staged methods keep one band on one thread: bands there would only add halo
        // rows (the median's six per band).
        let band_rows = if threads == 1 {
            height
        } else {
            BAND_ROWS.min(height)
        };
        let bands = if fused {
            Vec::new()
        } else {
            (0..height)
                .step_by(band_rows)
                .map(|y0| Band {
                    rows: y0..(y0 + band_rows).min(height),
                    interp: InterpScratch::new(width, layout.max_reach()),
                    median: Median7Scratch::new(width),
                    impulse: ImpulseScratch::new(&impulse),
                    p_c_low: vec![0; band_rows * width],
                })
                .collect()
        };
        // The fused method: runs of equal length (the last one shorter), so they are the
        // planes' chunks of `run_rows` rows.
        let runs = if fused {
            let run_rows = height.div_ceil(threads * RUNS_PER_THREAD);
            (0..height)
                .step_by(run_rows)
                .map(|y0| {
                    let rows = y0..(y0 + run_rows).min(height);
                    Run::new(rows, width, height, &layout, &impulse)
                })
                .collect()
        } else {
            Vec::new()
        };
        let pool = if threads > 1 && own_pool {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("mesopic-demosaic-{i}"))
                    .build()
                    .map_err(|e| PipelineError::value("threads", e.to_string()))?,
            )
        } else {
            None
        };
        Ok(Demosaicer {
            width,
            height,
            config: DemosaicConfig { threads, ..config },
            phases: ClassRows::new(&layout, width, height),
            impulse,
            layout,
            raw: Plane::new(width, height),
            pre_median: (config.denoise == Denoise::Median7).then(|| Rgbp::new(width, height)),
            bands,
            runs,
            pool,
        })
    }

    /// The settings in force.
    pub fn config(&self) -> &DemosaicConfig {
        &self.config
    }

    /// Demosaics `mosaic` into `out` (R, G, B, P planes of the same size, DN above black).
    /// Samples above the white level count as saturated (white).
    pub fn process(
        &mut self,
        mosaic: &MosaicView,
        out: &mut Rgbp<u16>,
    ) -> Result<(), PipelineError> {
        if (mosaic.width(), mosaic.height()) != (self.width, self.height) {
            return Err(PipelineError::geometry(
                "mosaic",
                format!(
                    "{}x{}, but this demosaicer was made for {}x{}",
                    mosaic.width(),
                    mosaic.height(),
                    self.width,
                    self.height
                ),
            ));
        }
        if (out.width(), out.height()) != (self.width, self.height) {
            return Err(PipelineError::geometry(
                "output",
                format!(
                    "{}x{} planes for a {}x{} mosaic",
                    out.width(),
                    out.height(),
                    self.width,
                    self.height
                ),
            ));
        }
        let parallel = self.config.threads > 1;
        match self.pool.take() {
            Some(pool) => {
                pool.install(|| self.run(mosaic, out, true));
                self.pool = Some(pool);
            }
            None => self.run(mosaic, out, parallel),
        }
        Ok(())
    }

    fn run(&mut self, mosaic: &MosaicView, out: &mut Rgbp<u16>, parallel: bool) {
        let Demosaicer {
            width: w,
            config,
            layout,
            phases,
            impulse,
            raw,
            pre_median,
            bands,
            runs,
            ..
        } = self;
        let (w, cfg) = (*w, *config);
        let max = mosaic.white_level() - mosaic.black_level();
        let filter = cfg.denoise == Denoise::Impulse;

        // Without a median between them, the paper method runs steps 2 (colour), 4 and 5 fused
        // per colour.
        let fused = cfg.method == Method::Paper && pre_median.is_none();

        // The fused method runs band by band in each run of rows (one run on one thread, one
        // per thread otherwise): each band's rows of the filtered mosaic and of P_high are made
        // just ahead of its colour passes (their reach below the band) and read back from
        // cache, instead of three whole-plane passes with the planes streamed from memory
        // between them. The same rows and kernels as the staged order.
        if fused {
            let h = raw.height();
            let chunk = runs[0].rows.len() * w;
            let [r, g, b, p] = &mut out.planes;
            let planes = [raw, r, g, b, p].map(|p| p.data_mut());
            let ctx = FusedFrame {
                cfg,
                layout,
                phases,
                impulse,
                mosaic,
                max,
                filter,
                width: w,
                height: h,
            };
            let [raw, r, g, b, p] = planes;
            if parallel {
                runs.par_iter_mut()
                    .zip(raw.par_chunks_mut(chunk))
                    .zip(r.par_chunks_mut(chunk))
                    .zip(g.par_chunks_mut(chunk))
                    .zip(b.par_chunks_mut(chunk))
                    .zip(p.par_chunks_mut(chunk))
                    .for_each(|(((((run, raw), r), g), b), p)| ctx.run(run, raw, [r, g, b, p]));
            } else {
                for (((((run, raw), r), g), b), p) in runs
                    .iter_mut()
                    .zip(raw.chunks_mut(chunk))
                    .zip(r.chunks_mut(chunk))
                    .zip(g.chunks_mut(chunk))
                    .zip(b.chunks_mut(chunk))
                    .zip(p.chunks_mut(chunk))
                {
                    ctx.run(run, raw, [r, g, b, p]);
                }
            }
            return;
        }

        // Stage 1: black level, white cap and (default) the impulse filter, on the mosaic.
        for_bands(parallel, bands, raw.data_mut(), w, |band, rows| {
            impulse_rows(
                cfg.isa,
                mosaic,
                layout,
                impulse,
                filter,
                band.rows.clone(),
                rows,
                &mut band.impulse,
            )
        });

        // The staged order (bilinear, or the median between steps 3 and 4), band by band.
        // Stage 2: P_high (own sites kept) and C_low of each colour, into the output planes or,
        // when a median follows, into the pre-median planes.
        {
            let interp_target = match pre_median.as_mut() {
                Some(pre) => pre,
                None => &mut *out,
            };
            for c in Channel::ALL {
                let plane = interp_target.plane_mut(c).data_mut();
                for_bands(parallel, bands, plane, w, |band, rows| {
                    let keep = c == Channel::P;
                    let r = band.rows.clone();
                    normconv_rows(
                        cfg.isa,
                        layout,
                        phases,
                        c,
                        Rows::of(raw),
                        max,
                        r,
                        keep,
                        rows,
                        &mut band.interp,
                    )
                });
            }
        }

        // Stage 3 (median7): the paper's 7x7 median of each interpolated plane.
        if let Some(pre) = pre_median.as_ref() {
            for c in Channel::ALL {
                let src = pre.plane(c);
                for_bands(
                    parallel,
                    bands,
                    out.plane_mut(c).data_mut(),
                    w,
                    |band, rows| {
                        median7_rows(cfg.isa, src, band.rows.clone(), rows, &mut band.median)
                    },
                );
            }
        }

        if cfg.method == Method::Paper {
            // Stages 4-5 after the median: P_c,low from P_high at the c sites, then the ratio.
            let [r, g, b, p] = &mut out.planes;
            let p: &Plane<u16> = p;
            for (c, plane) in [(Channel::R, r), (Channel::G, g), (Channel::B, b)] {
                for_bands(parallel, bands, plane.data_mut(), w, |band, rows| {
                    let n = band.rows.len() * w;
                    let pcl = &mut band.p_c_low[..n];
                    normconv_rows(
                        cfg.isa,
                        layout,
                        phases,
                        c,
                        Rows::of(p),
                        max,
                        band.rows.clone(),
                        false,
                        pcl,
                        &mut band.interp,
                    );
                    let p_rows = &p.data()[band.rows.start * w..band.rows.end * w];
                    ratio::ratio_row(cfg.isa, p_rows, pcl, rows, cfg.ratio_floor, max);
                });
            }
        }
    }
}

/// Runs `f` on every band with that band's rows of `plane`, serially or on the current rayon
/// pool. Bands cover the plane in order, so chunk `i` of `rows_of(band)` rows is band `i`'s.
fn for_bands<F>(parallel: bool, bands: &mut [Band], plane: &mut [u16], width: usize, f: F)
where
    F: Fn(&mut Band, &mut [u16]) + Sync,
{
    let chunk = bands[0].rows.len() * width;
    if parallel {
        bands
            .par_iter_mut()
            .zip(plane.par_chunks_mut(chunk))
            .for_each(|(b, rows)| f(b, rows));
    } else {
        bands
            .iter_mut()
            .zip(plane.chunks_mut(chunk))
            .for_each(|(b, rows)| f(b, rows));
    }
}

#[cfg(test)]
mod tests;
