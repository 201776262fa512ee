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
//! On one thread the default method runs band by band (filter, P_high, then the three colour
//! restores of 64 rows), so the intermediate planes are read back from cache, and each kernel's
//! ring of rows goes on from where the band above left it (no halo rows computed twice); with
//! more threads each stage runs over all bands in parallel before the next.

mod impulse;
mod interp;
pub mod layout;
pub mod median;
mod ratio;
pub mod reference;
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

/// Rows per band: 64 rows keep the halo a band recomputes (up to 2 x 3 rows of horizontal sums)
/// under 10%, give rayon a dozen pieces of a 736-row frame to balance two to eight cores, and
/// keep a band's rows of the filtered mosaic and P_high (2 x 64 x 2 B per column, 340 KB at
/// 1320 columns) in L2 for the three colour passes that read them.
const BAND_ROWS: usize = 64;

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
    bands: Vec<Band>,
    /// On one thread, the fused method's scratch of each class (by channel index) for all
    /// bands: each goes on from the horizontal sums the band above left in its ring.
    serial: Vec<InterpScratch>,
    /// On one thread, the impulse filter's scratch for all bands (it goes on from the rows
    /// the band above left in its ring).
    serial_impulse: ImpulseScratch,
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
        if width % n != 0 || height % n != 0 {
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
        // Bands on one thread too for the fused method (`run` makes each band's filtered
        // mosaic and P_high just ahead of its colour passes, which read them from cache). The
        // staged methods keep one band on one thread: bands there would only add halo rows
        // (the median's six per band).
        let fused = config.method == Method::Paper && config.denoise != Denoise::Median7;
        let band_rows = if threads == 1 && !fused {
            height
        } else {
            BAND_ROWS.min(height)
        };
        // On one thread the fused method runs every band with the `serial` scratch below, so
        // the bands' own interpolation and impulse scratch stay empty.
        let serial_fused = threads == 1 && fused;
        let band_width = if serial_fused { 0 } else { width };
        let bands = (0..height)
            .step_by(band_rows)
            .map(|y0| Band {
                rows: y0..(y0 + band_rows).min(height),
                interp: InterpScratch::new(band_width, layout.max_reach()),
                median: Median7Scratch::new(width),
                impulse: if serial_fused {
                    ImpulseScratch::unused()
                } else {
                    ImpulseScratch::new(&impulse)
                },
                p_c_low: vec![0; band_rows * width],
            })
            .collect();
        let serial = if serial_fused {
            let resuming = |_| InterpScratch::resuming(width, layout.max_reach());
            (0..Channel::ALL.len()).map(resuming).collect()
        } else {
            Vec::new()
        };
        let serial_impulse = if serial_fused {
            ImpulseScratch::resuming(&impulse)
        } else {
            ImpulseScratch::unused()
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
            serial,
            serial_impulse,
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
            serial,
            serial_impulse,
            ..
        } = self;
        let (w, cfg) = (*w, *config);
        let max = mosaic.white_level() - mosaic.black_level();
        let filter = cfg.denoise == Denoise::Impulse;

        // Without a median between them, the paper method runs steps 2 (colour), 4 and 5 fused
        // per colour below; stage 2 then only builds P_high.
        let fused = cfg.method == Method::Paper && pre_median.is_none();

        // On one thread the fused method runs band by band: each band's rows of the filtered
        // mosaic and of P_high are made just ahead of its colour passes (their reach below the
        // band) and read back from cache, instead of three whole-plane passes with the planes
        // streamed from memory between them. The same rows and kernels as the staged order.
        if fused && !parallel {
            let h = raw.height();
            let reach = layout.max_reach();
            let (mut raw_done, mut p_done) = (0, 0);
            let [r, g, b, p] = &mut out.planes;
            // A new frame: the rings' sums are of the last one.
            serial.iter_mut().for_each(InterpScratch::forget);
            serial_impulse.forget();
            for band in bands.iter_mut() {
                let p_end = (band.rows.end + reach).min(h);
                let raw_end = (p_end + reach).min(h);
                let raw_rows = &mut raw.data_mut()[raw_done * w..raw_end * w];
                let span = raw_done..raw_end;
                let scratch = &mut *serial_impulse;
                impulse_rows(
                    cfg.isa, mosaic, layout, impulse, filter, span, raw_rows, scratch,
                );
                raw_done = raw_end;
                let raw: &Plane<u16> = raw;
                let p_rows = &mut p.data_mut()[p_done * w..p_end * w];
                let (span, scratch) = (p_done..p_end, &mut serial[Channel::P.index()]);
                normconv_rows(
                    cfg.isa,
                    layout,
                    phases,
                    Channel::P,
                    raw,
                    max,
                    span,
                    true,
                    p_rows,
                    scratch,
                );
                p_done = p_end;
                let p: &Plane<u16> = p;
                let (y0, y1) = (band.rows.start * w, band.rows.end * w);
                for (c, plane) in [
                    (Channel::R, &mut *r),
                    (Channel::G, &mut *g),
                    (Channel::B, &mut *b),
                ] {
                    let rows = &mut plane.data_mut()[y0..y1];
                    let (span, floor) = (band.rows.clone(), cfg.ratio_floor);
                    let scratch = &mut serial[c.index()];
                    restore_rows(
                        cfg.isa, layout, phases, c, raw, p, span, floor, max, rows, scratch,
                    );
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

        // Stage 2: P_high (own sites kept) and C_low of each colour, into the output planes or,
        // when a median follows, into the pre-median planes.
        {
            let interp_target = match pre_median.as_mut() {
                Some(pre) => pre,
                None => &mut *out,
            };
            let classes: &[Channel] = if fused { &[Channel::P] } else { &Channel::ALL };
            for &c in classes {
                let plane = interp_target.plane_mut(c).data_mut();
                for_bands(parallel, bands, plane, w, |band, rows| {
                    let keep = c == Channel::P;
                    let r = band.rows.clone();
                    normconv_rows(
                        cfg.isa,
                        layout,
                        phases,
                        c,
                        raw,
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

        // Stages 2 (colour), 4 and 5 fused: C_low and P_c,low over the same sites, then the ratio.
        if fused {
            let [r, g, b, p] = &mut out.planes;
            let p: &Plane<u16> = p;
            // One task per band for all three colours: one barrier instead of three.
            for_bands3(parallel, bands, [r, g, b], w, |band, planes| {
                for (c, rows) in Channel::COLOURS.into_iter().zip(planes) {
                    let (r, floor) = (band.rows.clone(), cfg.ratio_floor);
                    let scratch = &mut band.interp;
                    restore_rows(
                        cfg.isa, layout, phases, c, raw, p, r, floor, max, rows, scratch,
                    )
                }
            });
        } else if cfg.method == Method::Paper {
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
                        p,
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

/// Like [`for_bands`] with the band's rows of three planes at once.
fn for_bands3<F>(
    parallel: bool,
    bands: &mut [Band],
    planes: [&mut Plane<u16>; 3],
    width: usize,
    f: F,
) where
    F: Fn(&mut Band, [&mut [u16]; 3]) + Sync,
{
    let chunk = bands[0].rows.len() * width;
    let [a, b, c] = planes;
    let (a, b, c) = (a.data_mut(), b.data_mut(), c.data_mut());
    if parallel {
        bands
            .par_iter_mut()
            .zip(a.par_chunks_mut(chunk))
            .zip(b.par_chunks_mut(chunk))
            .zip(c.par_chunks_mut(chunk))
            .for_each(|(((band, a), b), c)| f(band, [a, b, c]));
    } else {
        for (((band, a), b), c) in bands
            .iter_mut()
            .zip(a.chunks_mut(chunk))
            .zip(b.chunks_mut(chunk))
            .zip(c.chunks_mut(chunk))
        {
            f(band, [a, b, c]);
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
