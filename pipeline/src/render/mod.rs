//! Rendering (paper sections 4 and 6, model.md sections 4, 8 and 9): from absolute LMSR, the
//! viewer's thresholds `l(t)` and the scene's goal `l(inf)` to the display image.
//!
//! - [`display`]: the display matrix, von Kries white balance toward the display white, the
//!   sRGB/gamma transfer;
//! - [`brightness`]: the contributions `c_cones`, `c_rods`, the scaling `s-`/`s+` on luminance,
//!   Algorithm 1 and the video rule's kappa, per pixel;
//! - [`tonemap`]: the [`tonemap::ToneMap`] trait, `none` and Reinhard; [`durand`]: Durand &
//!   Dorsey 2002 with a bilateral grid (the default);
//! - [`encode`]: linear RGB to 8-bit codes through a fixed-point-indexed table;
//! - [`fastmath`]: the f32 log/exp approximations the passes use.
//!
//! [`Renderer`] owns every buffer (made in [`Renderer::new`]) and renders a frame in two row-band
//! passes around the tone mapper's analysis:
//!
//! 1. per pixel: Algorithm 1 at `l(inf)` (RGB and luminance) and the luminance at `l(t)`, so
//!    `post = kappa s+` (Eq. 25-26); the tone mapper's statistics on the way;
//! 2. [`tonemap::ToneMap::analyse`] (Durand: splat, blur, base range, temporal anchors);
//! 3. per row: the tone mapper's gains, `f_t = gain * hdr * post`, the optional mesopic
//!    compression, the saturated-pixel mask (white), clamp, encode.
//!
//! Nothing is allocated per frame; with `threads = 1` rayon is never called.
//!
//! The "compress mesopic and scotopic values as done in Kirk et al." step of section 6.1 is
//! [`MesopicCompression`]: the paper gives no formula, so it is a documented, switchable global
//! dimming by the adapting luminance, off by default (the kappa of the video rule already
//! renders a dark-adapted scene dim while the viewer adapts).

pub mod brightness;
pub mod display;
pub mod durand;
pub mod encode;
pub mod fastmath;
pub mod tonemap;

use std::str::FromStr;

use crate::error::PipelineError;
use crate::isa::Isa;
use crate::model::adaptation::Thresholds;
use crate::model::pupil::{area_from_diameter, PupilModel};
use crate::model::purkinje::PurkinjeParams;
use crate::model::scaling::ScalingParams;
use crate::planes::{Plane, Rgbp};
use crate::radiance::bands;

pub use brightness::{Kernel, Mode, PixelOut, PurkinjeF32, Rendering, ScaleF32};
pub use display::{DisplayModel, DisplayParams, Transfer, WhiteBalance, WhiteBalanceParams};
pub use durand::{Durand, DurandParams};
pub use encode::Encoder;
pub use tonemap::{NoTone, Reinhard, ReinhardParams, ToneInput, ToneMap, ToneStats};

/// Which tone mapper, with its settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ToneMapKind {
    /// Durand & Dorsey 2002 (the default).
    Durand(DurandParams),
    /// Reinhard et al. 2002, global.
    Reinhard(ReinhardParams),
    /// No compression: cd/m^2 shown 1:1 up to the display's peak.
    None,
}

impl Default for ToneMapKind {
    fn default() -> Self {
        ToneMapKind::Durand(DurandParams::default())
    }
}

impl ToneMapKind {
    /// The command-line name.
    pub fn name(&self) -> &'static str {
        match self {
            ToneMapKind::Durand(_) => "durand",
            ToneMapKind::Reinhard(_) => "reinhard",
            ToneMapKind::None => "none",
        }
    }
}

impl FromStr for ToneMapKind {
    type Err = String;
    /// `durand`, `reinhard` or `none`, each with its default settings.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "durand" => Ok(ToneMapKind::Durand(DurandParams::default())),
            "reinhard" => Ok(ToneMapKind::Reinhard(ReinhardParams::default())),
            "none" => Ok(ToneMapKind::None),
            other => Err(format!(
                "unknown tone mapping {other:?}; expected durand, reinhard or none"
            )),
        }
    }
}

/// The pupil that converts cd/m^2 to trolands for the Purkinje shift (model.md section 5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pupil {
    /// Diameter from the adapting luminance `l_cones sqrt(rho)` of each rendering.
    Model(PupilModel),
    /// A fixed diameter, mm.
    FixedDiameterMm(f64),
}

impl Default for Pupil {
    fn default() -> Self {
        Pupil::Model(PupilModel::default())
    }
}

impl Pupil {
    /// Pupil area, mm^2, for a viewer whose cone threshold is `l_cones` (cd/m^2).
    pub fn area_mm2(&self, l_cones: f64, rho: f64) -> f64 {
        match *self {
            Pupil::Model(m) => m.area_mm2(l_cones * rho.sqrt()),
            Pupil::FixedDiameterMm(d) => area_from_diameter(d),
        }
    }
}

/// The "compress mesopic and scotopic values as done in Kirk et al." step (paper 6.1).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum MesopicCompression {
    /// Off (the default; see the module docs).
    #[default]
    Off,
    /// Multiply the image by `min(1, La / photopic_cd_m2)^exponent`, `La = l_cones(t)
    /// sqrt(rho)` the luminance the viewer is adapted to: below the photopic range the display
    /// image dims by `exponent` decades per decade of adaptation.
    Dim {
        /// Upper end of the mesopic range, cd/m^2 (3: the figure Kirk & O'Brien and the CIE
        /// mesopic photometry literature use for the onset of rod intrusion).
        photopic_cd_m2: f64,
        /// Decades of display dimming per decade of adaptation below it.
        exponent: f64,
    },
}

impl MesopicCompression {
    /// The default dimming when switched on: 3 cd/m^2, 0.25 decade per decade (a scene at
    /// 0.003 cd/m^2 shows at 10^-0.75 = 18% of its tone-mapped brightness).
    pub const DIM_DEFAULT: MesopicCompression = MesopicCompression::Dim {
        photopic_cd_m2: 3.0,
        exponent: 0.25,
    };

    /// The factor for a viewer with cone threshold `l_cones`.
    pub fn factor(&self, l_cones: f64, rho: f64) -> f64 {
        match *self {
            MesopicCompression::Off => 1.0,
            MesopicCompression::Dim {
                photopic_cd_m2,
                exponent,
            } => (l_cones * rho.sqrt() / photopic_cd_m2)
                .min(1.0)
                .powf(exponent),
        }
    }
}

/// Everything that decides how a frame is rendered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderSettings {
    pub mode: Mode,
    pub white_balance: WhiteBalanceParams,
    pub tonemap: ToneMapKind,
    /// `s-`/`s+` constants (rho also sets the adapting luminance `l_cones sqrt(rho)`).
    pub scaling: ScalingParams,
    pub purkinje: PurkinjeParams,
    pub pupil: Pupil,
    pub mesopic_compression: MesopicCompression,
    /// Row bands in the caller's rayon pool; 1 = serial.
    pub threads: usize,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            mode: Mode::Full,
            white_balance: WhiteBalanceParams::default(),
            tonemap: ToneMapKind::default(),
            scaling: ScalingParams::default(),
            purkinje: PurkinjeParams::default(),
            pupil: Pupil::default(),
            mesopic_compression: MesopicCompression::Off,
            threads: 1,
        }
    }
}

/// The viewer's state and the scene's goal for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// `l(t)`: the viewer's current thresholds.
    pub now: Thresholds,
    /// `l(inf)`: the thresholds the viewer would reach on this scene.
    pub goal: Thresholds,
}

impl View {
    /// A viewer fully adapted to `goal` (a still; kappa = 1).
    pub fn adapted(goal: Thresholds) -> View {
        View { now: goal, goal }
    }
}

/// What one rendered frame saw.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RenderReport {
    /// Pixels with a positive luminance at `l(inf)` (neither black nor saturated).
    pub visible_pixels: u64,
    /// Pixels rendered white by the saturation mask.
    pub saturated_pixels: u64,
    /// Mean kappa over the visible pixels (1 when adapted).
    pub kappa_mean: f64,
    /// The von Kries gains applied to the cones (L, M, S).
    pub white_gains: [f64; 3],
}

/// Where [`Renderer::render`] writes: 8-bit RGB (the display) or linear display RGB before
/// clamping and encoding (tests, HDR outputs). Both interleaved, `3 * width * height` long.
pub enum Output<'a> {
    Rgb8(&'a mut [u8]),
    Linear(&'a mut [f32]),
}

/// One band of pass 1: its first sample and its rows of every output plane.
struct PassA<'a> {
    start: usize,
    hdr: [&'a mut [f32]; 3],
    lum: &'a mut [f32],
    log: &'a mut [f32],
    post: &'a mut [f32],
    stats: ToneStats,
    visible: u64,
    saturated: u64,
    kappa_sum: f64,
}

/// One band of the grey-world reduction.
struct Mean {
    start: usize,
    len: usize,
    sum: [f64; 3],
}

/// One band of pass 3.
struct PassC<'a> {
    y0: usize,
    out: OutBand<'a>,
    gains: &'a mut [f32],
}

enum OutBand<'a> {
    Rgb8(&'a mut [u8]),
    Linear(&'a mut [f32]),
}

/// The render stage for one frame size: every buffer made once.
#[derive(Debug)]
pub struct Renderer {
    width: usize,
    height: usize,
    settings: RenderSettings,
    display: DisplayModel,
    encoder: Encoder,
    tone: Box<dyn ToneMap>,
    hdr: [Plane<f32>; 3],
    lum: Plane<f32>,
    log: Plane<f32>,
    post: Plane<f32>,
    /// One row of gains per band.
    gain_rows: Vec<Vec<f32>>,
    /// Instruction set of the pixel passes.
    isa: Isa,
}

impl Renderer {
    /// A renderer for `width x height` frames on `display` with `settings`.
    pub fn new(
        width: usize,
        height: usize,
        display: DisplayParams,
        settings: RenderSettings,
    ) -> Result<Renderer, PipelineError> {
        if width == 0 || height == 0 {
            return Err(PipelineError::geometry(
                "render.size",
                format!("{width}x{height} is empty"),
            ));
        }
        bands::check_threads(settings.threads)?;
        settings.scaling.validate()?;
        settings.purkinje.validate()?;
        let wb = settings.white_balance;
        if !(0.0..=1.0).contains(&wb.degree) {
            return Err(PipelineError::value(
                "white_balance.degree",
                format!("{}; expected 0 to 1", wb.degree),
            ));
        }
        let display_model = DisplayModel::new(display)?;
        if let WhiteBalance::Fixed(e) = wb.mode {
            display_model.gains(e, wb.degree).ok_or_else(|| {
                PipelineError::value(
                    "white_balance.white",
                    format!("{e:?}; expected a positive finite LMS white"),
                )
            })?;
        }
        if let Pupil::FixedDiameterMm(d) = settings.pupil {
            if !(d.is_finite() && d > 0.0) {
                return Err(PipelineError::value(
                    "pupil_diameter_mm",
                    format!("{d}; expected a positive diameter"),
                ));
            }
        }
        if let MesopicCompression::Dim {
            photopic_cd_m2,
            exponent,
        } = settings.mesopic_compression
        {
            if !(photopic_cd_m2.is_finite()
                && photopic_cd_m2 > 0.0
                && exponent.is_finite()
                && exponent >= 0.0)
            {
                return Err(PipelineError::value(
                    "mesopic_compression",
                    "expected a positive photopic limit and an exponent >= 0",
                ));
            }
        }
        let tone: Box<dyn ToneMap> = match settings.tonemap {
            ToneMapKind::Durand(p) => Box::new(Durand::new(width, height, settings.threads, p)?),
            ToneMapKind::Reinhard(p) => Box::new(Reinhard::new(p)?),
            ToneMapKind::None => Box::new(NoTone::new(display.peak_luminance)?),
        };
        let bands_n = height.div_ceil(bands::rows_per_band(height, settings.threads));
        Ok(Renderer {
            width,
            height,
            settings,
            display: display_model,
            encoder: Encoder::new(display.transfer),
            tone,
            hdr: std::array::from_fn(|_| Plane::new(width, height)),
            lum: Plane::new(width, height),
            log: Plane::new(width, height),
            post: Plane::new(width, height),
            gain_rows: (0..bands_n).map(|_| vec![0.0; width]).collect(),
            isa: Isa::detect(),
        })
    }

    /// The settings in force.
    pub fn settings(&self) -> &RenderSettings {
        &self.settings
    }

    /// The display model.
    pub fn display(&self) -> &DisplayModel {
        &self.display
    }

    /// Forgets the tone mapper's temporal state (scene cut, new clip).
    pub fn reset(&mut self) {
        self.tone.reset();
    }

    /// The tone mapper's input luminance of the last frame (`Y(hdr(l(inf)))`).
    pub fn luminance(&self) -> &Plane<f32> {
        &self.lum
    }

    /// The rendering at `l(inf)` before tone mapping of the last frame (R, G, B planes).
    pub fn hdr(&self) -> &[Plane<f32>; 3] {
        &self.hdr
    }

    fn kernel(&self, view: &View, gains: [f64; 3]) -> Result<Kernel, PipelineError> {
        let s = &self.settings;
        let rendering = |t: &Thresholds| -> Result<Rendering, PipelineError> {
            let area = s.pupil.area_mm2(t.cones, s.scaling.rho);
            Ok(Rendering {
                cones: ScaleF32::new(&s.scaling, t.cones)?,
                rods: ScaleF32::new(&s.scaling, t.rods)?,
                purkinje: PurkinjeF32::new(&s.purkinje, area)?,
            })
        };
        let goal = rendering(&view.goal)?;
        let now = if view.now == view.goal {
            None
        } else {
            Some(rendering(&view.now)?)
        };
        Ok(Kernel {
            cones: self.display.pixel_matrix(gains),
            rods: self.display.pixel_matrix(self.display.reference_gains()),
            goal,
            now,
            mode: s.mode,
        })
    }

    fn white_gains(&self, lmsr: &Rgbp<f32>, mask: &Plane<u8>) -> [f64; 3] {
        let wb = self.settings.white_balance;
        let reference = self.display.reference_gains();
        match wb.mode {
            WhiteBalance::Reference => reference,
            WhiteBalance::Fixed(e) => self.display.gains(e, wb.degree).unwrap_or(reference),
            WhiteBalance::GreyWorld => {
                let n = bands::rows_per_band(self.height, self.settings.threads) * self.width;
                let total = self.width * self.height;
                let mut jobs: heapless::Vec<Mean, { bands::MAX_BANDS }> = heapless::Vec::new();
                let mut start = 0;
                while start < total {
                    let len = n.min(total - start);
                    // Cannot fail: rows_per_band makes at most MAX_BANDS bands.
                    let _ = jobs.push(Mean {
                        start,
                        len,
                        sum: [0.0; 3],
                    });
                    start += len;
                }
                bands::run(&mut jobs, self.settings.threads, |job| {
                    let r = job.start..job.start + job.len;
                    let m = &mask.data()[r.clone()];
                    let [l, mm, s, _] = &lmsr.planes;
                    let (l, mm, s) = (&l.data()[r.clone()], &mm.data()[r.clone()], &s.data()[r]);
                    let mut acc = [0.0f64; 3];
                    for i in 0..m.len() {
                        // Unsaturated pixels with light in every cone class.
                        if m[i] == 0 && l[i] > 0.0 && mm[i] > 0.0 && s[i] > 0.0 {
                            acc[0] += f64::from(l[i]);
                            acc[1] += f64::from(mm[i]);
                            acc[2] += f64::from(s[i]);
                        }
                    }
                    job.sum = acc;
                });
                let mut sum = [0.0f64; 3];
                for j in &jobs {
                    for (s, v) in sum.iter_mut().zip(j.sum) {
                        *s += v;
                    }
                }
                self.display.gains(sum, wb.degree).unwrap_or(reference)
            }
        }
    }

    /// Renders one frame: `lmsr` (L, M, S, R planes in model units), `y` (photopic luminance)
    /// and `mask` (non-zero = saturated, rendered white) for the viewer and goal of `view`.
    /// `dt_s` is the real time since the previous frame (`None` for a still or a first frame:
    /// the tone mapper's temporal filters restart). Allocates nothing.
    pub fn render(
        &mut self,
        lmsr: &Rgbp<f32>,
        y: &Plane<f32>,
        mask: &Plane<u8>,
        view: &View,
        dt_s: Option<f64>,
        out: Output<'_>,
    ) -> Result<RenderReport, PipelineError> {
        let (w, h) = (self.width, self.height);
        for (name, pw, ph) in [
            ("lmsr", lmsr.width(), lmsr.height()),
            ("y", y.width(), y.height()),
            ("mask", mask.width(), mask.height()),
        ] {
            if (pw, ph) != (w, h) {
                return Err(PipelineError::geometry(
                    name,
                    format!("{pw}x{ph}, but the renderer was made for {w}x{h}"),
                ));
            }
        }
        let need = 3 * w * h;
        let got = match &out {
            Output::Rgb8(o) => o.len(),
            Output::Linear(o) => o.len(),
        };
        if got != need {
            return Err(PipelineError::geometry(
                "output",
                format!("{got} values; a {w}x{h} RGB frame needs {need}"),
            ));
        }
        let gains = self.white_gains(lmsr, mask);
        let kernel = self.kernel(view, gains)?;
        let threads = self.settings.threads;
        let rows = bands::rows_per_band(h, threads);
        let n = rows * w;

        // Pass 1: Algorithm 1 and kappa per pixel.
        let [h0, h1, h2] = &mut self.hdr;
        let mut jobs: heapless::Vec<PassA<'_>, { bands::MAX_BANDS }> = heapless::Vec::new();
        let it = h0
            .data_mut()
            .chunks_mut(n)
            .zip(h1.data_mut().chunks_mut(n))
            .zip(h2.data_mut().chunks_mut(n))
            .zip(self.lum.data_mut().chunks_mut(n))
            .zip(self.log.data_mut().chunks_mut(n))
            .zip(self.post.data_mut().chunks_mut(n));
        let mut start = 0;
        for (((((a, b), c), lum), log), post) in it {
            let len = a.len();
            // Cannot fail: rows_per_band makes at most MAX_BANDS bands.
            let _ = jobs.push(PassA {
                start,
                hdr: [a, b, c],
                lum,
                log,
                post,
                stats: ToneStats::default(),
                visible: 0,
                saturated: 0,
                kappa_sum: 0.0,
            });
            start += len;
        }
        let isa = self.isa;
        bands::run(&mut jobs, threads, |job| {
            pass_a(isa, &kernel, lmsr, y, mask, job)
        });
        let mut stats = ToneStats::default();
        let mut report = RenderReport {
            white_gains: gains,
            ..RenderReport::default()
        };
        let mut kappa_sum = 0.0;
        for j in &jobs {
            stats.merge(&j.stats);
            report.visible_pixels += j.visible;
            report.saturated_pixels += j.saturated;
            kappa_sum += j.kappa_sum;
        }
        drop(jobs);
        if report.visible_pixels > 0 {
            report.kappa_mean = kappa_sum / report.visible_pixels as f64;
        }

        // Pass 2: the tone mapper's statistics.
        self.tone.analyse(&ToneInput {
            width: w,
            height: h,
            lum: self.lum.data(),
            log_lum: self.log.data(),
            stats,
            dt_s,
            threads,
        });

        // Pass 3: gains, f_t, mask, encode.
        let dim = self
            .settings
            .mesopic_compression
            .factor(view.now.cones, self.settings.scaling.rho) as f32;
        let tone: &dyn ToneMap = &*self.tone;
        let ctx = Finish {
            width: w,
            hdr: [self.hdr[0].data(), self.hdr[1].data(), self.hdr[2].data()],
            lum: self.lum.data(),
            log: self.log.data(),
            post: self.post.data(),
            mask: mask.data(),
            tone,
            dim,
            encoder: &self.encoder,
        };
        let mut jobs: heapless::Vec<PassC<'_>, { bands::MAX_BANDS }> = heapless::Vec::new();
        match out {
            Output::Rgb8(o) => {
                for (i, (chunk, g)) in o
                    .chunks_mut(3 * n)
                    .zip(self.gain_rows.iter_mut())
                    .enumerate()
                {
                    let _ = jobs.push(PassC {
                        y0: i * rows,
                        out: OutBand::Rgb8(chunk),
                        gains: g,
                    });
                }
            }
            Output::Linear(o) => {
                for (i, (chunk, g)) in o
                    .chunks_mut(3 * n)
                    .zip(self.gain_rows.iter_mut())
                    .enumerate()
                {
                    let _ = jobs.push(PassC {
                        y0: i * rows,
                        out: OutBand::Linear(chunk),
                        gains: g,
                    });
                }
            }
        }
        bands::run(&mut jobs, threads, |job| ctx.band(job));
        Ok(report)
    }
}

/// Pixels per inner chunk of pass 1. Why 64: the chunk's kappa values live on the stack (256
/// bytes) between the branch-free kernel loop (which vectorises) and the statistics loop.
const CHUNK: usize = 64;

/// Pass 1 on one band: the kernel on every pixel (compiled for the CPU's widest vectors, see
/// [`pass_a`]), then the statistics.
#[inline(always)]
fn pass_a_body(
    kernel: &Kernel,
    lmsr: &Rgbp<f32>,
    y: &Plane<f32>,
    mask: &Plane<u8>,
    job: &mut PassA<'_>,
) {
    let len = job.lum.len();
    let r = job.start..job.start + len;
    let [pl, pm, ps, pr] = &lmsr.planes;
    let (pl, pm, ps, pr) = (
        &pl.data()[r.clone()],
        &pm.data()[r.clone()],
        &ps.data()[r.clone()],
        &pr.data()[r.clone()],
    );
    let py = &y.data()[r.clone()];
    let mk = &mask.data()[r];
    let [h0, h1, h2] = &mut job.hdr;
    let mut stats = ToneStats::default();
    let (mut visible, mut saturated, mut kappa_sum) = (0u64, 0u64, 0.0f64);
    let mut kappa = [0.0f32; CHUNK];
    let mut c0 = 0;
    while c0 < len {
        let n = CHUNK.min(len - c0);
        let rng = c0..c0 + n;
        let (pl, pm, ps, pr, py, mk) = (
            &pl[rng.clone()],
            &pm[rng.clone()],
            &ps[rng.clone()],
            &pr[rng.clone()],
            &py[rng.clone()],
            &mk[rng.clone()],
        );
        let (h0, h1, h2) = (
            &mut h0[rng.clone()],
            &mut h1[rng.clone()],
            &mut h2[rng.clone()],
        );
        let (lum, log, post) = (
            &mut job.lum[rng.clone()],
            &mut job.log[rng.clone()],
            &mut job.post[rng],
        );
        // Loop 1, branch-free: saturated pixels are computed and then zeroed by selects. One
        // loop per case of the video rule, so neither has a branch inside.
        macro_rules! store {
            ($i:ident, $o:expr) => {{
                let o = $o;
                let keep = mk[$i] == 0;
                h0[$i] = if keep { o.hdr[0] } else { 0.0 };
                h1[$i] = if keep { o.hdr[1] } else { 0.0 };
                h2[$i] = if keep { o.hdr[2] } else { 0.0 };
                let l = if keep { o.lum } else { 0.0 };
                lum[$i] = l;
                post[$i] = if keep { o.post } else { 0.0 };
                // Only normal positive luminances take part (fastmath::log10's domain).
                let valid = (f32::MIN_POSITIVE..f32::INFINITY).contains(&l);
                log[$i] = if valid {
                    fastmath::log10(l.max(f32::MIN_POSITIVE))
                } else {
                    f32::NEG_INFINITY
                };
                kappa[$i] = if valid { o.kappa } else { 0.0 };
            }};
        }
        match &kernel.now {
            None => {
                for i in 0..n {
                    store!(i, kernel.pixel_adapted([pl[i], pm[i], ps[i], pr[i]], py[i]));
                }
            }
            Some(now) => {
                for i in 0..n {
                    store!(
                        i,
                        kernel.pixel_adapting(now, [pl[i], pm[i], ps[i], pr[i]], py[i])
                    );
                }
            }
        }
        // Loop 2: statistics.
        for i in 0..n {
            saturated += u64::from(mk[i] != 0);
            let lg = log[i];
            if lg > f32::NEG_INFINITY {
                stats.add(lg);
                visible += 1;
                kappa_sum += f64::from(kappa[i]);
            }
        }
        c0 += n;
    }
    job.stats = stats;
    job.visible = visible;
    job.saturated = saturated;
    job.kappa_sum = kappa_sum;
}

/// Pass 1 on one band, compiled for the baseline target.
fn pass_a_scalar(
    kernel: &Kernel,
    lmsr: &Rgbp<f32>,
    y: &Plane<f32>,
    mask: &Plane<u8>,
    job: &mut PassA<'_>,
) {
    pass_a_body(kernel, lmsr, y, mask, job)
}

/// Pass 1 on one band, compiled with AVX2 (8 f32 lanes). Same source, no FMA contraction (Rust
/// never contracts), so the same arithmetic as the baseline build up to the order LLVM keeps.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn pass_a_avx2(
    kernel: &Kernel,
    lmsr: &Rgbp<f32>,
    y: &Plane<f32>,
    mask: &Plane<u8>,
    job: &mut PassA<'_>,
) {
    pass_a_body(kernel, lmsr, y, mask, job)
}

/// Pass 1 on one band with the widest vectors the CPU has.
fn pass_a(
    isa: Isa,
    kernel: &Kernel,
    lmsr: &Rgbp<f32>,
    y: &Plane<f32>,
    mask: &Plane<u8>,
    job: &mut PassA<'_>,
) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `isa` is Avx2 only when the CPU supports it (checked in `Renderer::new`).
        Isa::Avx2 => unsafe { pass_a_avx2(kernel, lmsr, y, mask, job) },
        _ => pass_a_scalar(kernel, lmsr, y, mask, job),
    }
}

/// What pass 3 reads.
struct Finish<'a> {
    width: usize,
    hdr: [&'a [f32]; 3],
    lum: &'a [f32],
    log: &'a [f32],
    post: &'a [f32],
    mask: &'a [u8],
    tone: &'a dyn ToneMap,
    dim: f32,
    encoder: &'a Encoder,
}

impl Finish<'_> {
    fn band(&self, job: &mut PassC<'_>) {
        let w = self.width;
        let rows = match &job.out {
            OutBand::Rgb8(o) => o.len(),
            OutBand::Linear(o) => o.len(),
        } / (3 * w);
        for ry in 0..rows {
            let yy = job.y0 + ry;
            let r = yy * w..(yy + 1) * w;
            let g = &mut job.gains[..w];
            self.tone
                .gains_row(yy, &self.lum[r.clone()], &self.log[r.clone()], g);
            let (h0, h1, h2) = (
                &self.hdr[0][r.clone()],
                &self.hdr[1][r.clone()],
                &self.hdr[2][r.clone()],
            );
            let post = &self.post[r.clone()];
            let mask = &self.mask[r];
            match &mut job.out {
                OutBand::Rgb8(o) => {
                    let o = &mut o[ry * 3 * w..(ry + 1) * 3 * w];
                    for x in 0..w {
                        let px = &mut o[3 * x..3 * x + 3];
                        if mask[x] != 0 {
                            px.fill(255);
                            continue;
                        }
                        let k = g[x] * post[x] * self.dim;
                        px[0] = self.encoder.encode(h0[x] * k);
                        px[1] = self.encoder.encode(h1[x] * k);
                        px[2] = self.encoder.encode(h2[x] * k);
                    }
                }
                OutBand::Linear(o) => {
                    let o = &mut o[ry * 3 * w..(ry + 1) * 3 * w];
                    for x in 0..w {
                        let px = &mut o[3 * x..3 * x + 3];
                        if mask[x] != 0 {
                            px.fill(1.0);
                            continue;
                        }
                        let k = g[x] * post[x] * self.dim;
                        px[0] = h0[x] * k;
                        px[1] = h1[x] * k;
                        px[2] = h2[x] * k;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
// Tests build planes pixel by pixel and channel by channel: indices read clearer.
#[allow(clippy::needless_range_loop)]
mod tests;
