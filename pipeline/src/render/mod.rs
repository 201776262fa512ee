//! Rendering (paper sections 4 and 6, model.md sections 4, 8 and 9): from absolute LMSR, the
//! viewer's thresholds `l(t)` and the scene's goal `l(inf)` to the display image.
//!
//! - [`display`]: the display matrix, von Kries white balance toward the display white, the
//!   sRGB/gamma transfer;
//! - [`brightness`]: the contributions `c_cones`, `c_rods`, the scaling `s-`/`s+` on luminance,
//!   Algorithm 1 and the video rule's kappa, per pixel;
//! - [`tonemap`]: the [`tonemap::ToneMap`] trait, `none` and Reinhard; [`durand`]: Durand &
//!   Dorsey 2002 with a bilateral grid (the default);
//! - [`encode`]: linear RGB to 8-bit codes through a table indexed by the bits of the f32
//!   value (exact rounding, no square root or search);
//! - [`kernel`]: the vector block kernels of the two passes (AVX2 / SSE4.1 / NEON, chosen by
//!   [`Isa`] at run time; `Isa::Scalar` runs the per-pixel references) and the gamut mapping;
//!   `finish_avx512` and `durand_avx512`: the 16-lane copies of the final step and of Durand's
//!   slice that `Isa::Avx512` runs (the same codes and bits as their AVX2 copies);
//! - [`fastmath`]: the f32 log/exp/rsqrt approximations the passes use.
//!
//! [`Renderer`] owns every buffer (made in [`Renderer::new`]) and renders a frame in two
//! row-band passes around the tone mapper's analysis, with no frame-sized f32 plane between
//! them:
//!
//! 1. on the tone mapper's samples (every `step`-th pixel of every `step`-th row, the step the
//!    tone mapper asks for: Durand's `splat_step`, by default the largest that keeps 6.4
//!    samples per spatial sigma, never below 2: 4 at 1320x736, 2 at 320x240):
//!    the luminance at `l(inf)` (Algorithm 1), its log10 into a small sample plane, and the
//!    statistics;
//! 2. [`tonemap::ToneMap::analyse`] on the samples (Durand: splat into the bilateral grid,
//!    blur, base range, temporal anchors);
//! 3. per row, in band-local row buffers that stay in cache: Algorithm 1 at `l(inf)` (RGB and
//!    luminance) and the luminance at `l(t)`, so `post = kappa s+` (Eq. 25-26); the tone
//!    mapper's gains (Durand: the grid sliced at the row); `f_t = gain * hdr * post`, the
//!    optional mesopic compression, the gamut mapping ([`kernel::gamut_map`]), the
//!    saturated-pixel mask (white), the encoder.
//!
//! Pass 3 recomputes the luminance that pass 1 computed on its samples (bit for bit the same
//! number, the same code): a quarter of the pixels' luminance costs less than writing and
//! re-reading five frame-sized planes. The tone mapper's statistics (log-average, range) come
//! from the samples only; `render/durand.rs` measures what the subsampling changes.
//!
//! Video frames after the first skip passes 1 and 2: the fused pass (`crate::fused`,
//! [`Renderer::begin_rows`]) renders each row with the previous frame's analysis, keeps the
//! row's samples (pass 1's numbers, bit for bit) and [`Renderer::end_rows`] analyses them for
//! the next frame.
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
#[cfg(target_arch = "x86_64")]
mod durand_avx512;
pub mod encode;
pub mod fastmath;
#[cfg(target_arch = "x86_64")]
mod finish_avx512;
pub mod kernel;
mod simd;
pub mod tonemap;

use std::str::FromStr;

use crate::color::PhotopicWeights;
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
    /// Diameter from the adapting luminance `l_cones sqrt(rho)` of the goal `l(inf)`, the
    /// steady state for the scene in view; both renderings of a frame use it (the pupil
    /// follows the light in seconds, the retina in minutes: docs/model.md, "Pupil").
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

impl FromStr for MesopicCompression {
    type Err = String;
    /// `off`, `dim` ([`MesopicCompression::DIM_DEFAULT`]) or `dim:PHOTOPIC_CD:EXPONENT`
    /// (a positive cd/m^2 and an exponent >= 0), the command-line form.
    fn from_str(s: &str) -> Result<Self, String> {
        const USAGE: &str = "expected off, dim or dim:PHOTOPIC_CD:EXPONENT (e.g. dim:3:0.25)";
        let mut parts = s.trim().split(':');
        match (parts.next(), parts.next(), parts.next(), parts.next()) {
            (Some("off"), None, None, None) => Ok(MesopicCompression::Off),
            (Some("dim"), None, None, None) => Ok(MesopicCompression::DIM_DEFAULT),
            (Some("dim"), Some(p), Some(e), None) => {
                let p: f64 = p
                    .trim()
                    .parse()
                    .map_err(|_| format!("{s:?}: photopic limit {p:?} is not a number; {USAGE}"))?;
                let e: f64 = e
                    .trim()
                    .parse()
                    .map_err(|_| format!("{s:?}: exponent {e:?} is not a number; {USAGE}"))?;
                if !(p.is_finite() && p > 0.0) {
                    return Err(format!(
                        "{s:?}: the photopic limit must be a positive cd/m^2; {USAGE}"
                    ));
                }
                if !(e.is_finite() && e >= 0.0) {
                    return Err(format!("{s:?}: the exponent must be >= 0; {USAGE}"));
                }
                Ok(MesopicCompression::Dim {
                    photopic_cd_m2: p,
                    exponent: e,
                })
            }
            _ => Err(format!("{s:?}: {USAGE}")),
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

/// Where [`Renderer::render_with`] takes the photopic luminance `Y` from.
#[derive(Debug, Clone, Copy)]
pub enum Luminance<'a> {
    /// A plane of the frame's size (the HDR merge's `Y`).
    Plane(&'a Plane<f32>),
    /// `Y = l L + m M` computed per pixel in the kernels (model.md section 0; pass the merge's
    /// weights so that the numbers are the ones its plane would hold).
    FromLm(PhotopicWeights),
}

/// Where [`Renderer::render`] writes: 8-bit RGB (the display) or linear display RGB before
/// clamping and encoding (tests, HDR outputs). Both interleaved, `3 * width * height` long.
pub enum Output<'a> {
    Rgb8(&'a mut [u8]),
    Linear(&'a mut [f32]),
}

/// One band of the grey-world reduction.
struct Mean {
    start: usize,
    len: usize,
    sum: [f64; 3],
}

/// A band's own row buffers (made in [`Renderer::new`]): pass 2's outputs for one row, the
/// tone mapper's row scratch, and pass 1's compact sample row. One row of them stays in L1/L2
/// between the kernel, the gains and the encoder.
#[derive(Debug)]
struct BandBuf {
    rgb: [Vec<f32>; 3],
    lum: Vec<f32>,
    log: Vec<f32>,
    post: Vec<f32>,
    gains: Vec<f32>,
    /// The final step's planar linear RGB row (three rows of `width`).
    lin: Vec<f32>,
    tone: Vec<f32>,
    samp: [Vec<f32>; 5],
    samp_mask: Vec<u8>,
}

impl BandBuf {
    fn new(width: usize, sample_width: usize, tone_scratch: usize) -> BandBuf {
        BandBuf {
            rgb: std::array::from_fn(|_| vec![0.0; width]),
            lum: vec![0.0; width],
            log: vec![0.0; width],
            post: vec![0.0; width],
            gains: vec![0.0; width],
            lin: vec![0.0; 3 * width],
            tone: vec![0.0; tone_scratch],
            samp: std::array::from_fn(|_| vec![0.0; sample_width]),
            samp_mask: vec![0; sample_width],
        }
    }
}

impl BandBuf {
    /// The middle of a row in both render orders: Algorithm 1 and kappa into the row
    /// buffers, then the tone mapper's gains of row `yy`.
    fn kernel_row(
        &mut self,
        isa: Isa,
        k: &Kernel,
        frame: &kernel::Frame,
        tone: &dyn ToneMap,
        yy: usize,
        inp: kernel::RowIn<'_>,
    ) -> kernel::RowAcc {
        let [r0, r1, r2] = &mut self.rgb;
        let acc = kernel::full_row(
            isa,
            k,
            frame,
            inp,
            &mut kernel::RowOut {
                rgb: [r0, r1, r2],
                lum: &mut self.lum,
                log: &mut self.log,
                post: &mut self.post,
            },
        );
        tone.gains_row(
            isa,
            yy,
            &self.lum,
            &self.log,
            &mut self.tone,
            &mut self.gains,
        );
        acc
    }

    /// The final step's inputs from the row buffers (after [`BandBuf::kernel_row`]), and
    /// its scratch row.
    fn finish_in<'a>(&'a mut self, mask: &'a [u8]) -> (kernel::FinishIn<'a>, &'a mut [f32]) {
        let fin = kernel::FinishIn {
            gains: &self.gains,
            post: &self.post,
            rgb: [&self.rgb[0], &self.rgb[1], &self.rgb[2]],
            mask,
        };
        (fin, &mut self.lin)
    }
}

/// One band of pass 1: its rows, its sample rows, its statistics.
struct Pass1<'a> {
    rows: std::ops::Range<usize>,
    first_sample_row: usize,
    samples: &'a mut [f32],
    buf: &'a mut BandBuf,
    stats: ToneStats,
}

/// One band of pass 2: its rows, its output rows, what it counted.
struct Pass2<'a> {
    rows: std::ops::Range<usize>,
    out: OutBand<'a>,
    buf: &'a mut BandBuf,
    acc: kernel::RowAcc,
    saturated: u64,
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
    /// The tone mapper's analysis samples (log10 luminance at `l(inf)` of every `step`-th
    /// pixel of every `step`-th row): the only frame-sized buffer the passes share.
    samples: Vec<f32>,
    step: usize,
    /// Row buffers, one set per band.
    bufs: Vec<BandBuf>,
    /// Instruction set of the pixel passes.
    isa: Isa,
    /// Whether the tone mapper holds an analysis of a frame (since `new` or `reset`): the
    /// fused pass ([`Renderer::begin_rows`]) renders with the previous frame's.
    analysed: bool,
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
        let step = tone.sample_step().max(1);
        let sw = width.div_ceil(step);
        let tone_scratch = tone.scratch_len();
        Ok(Renderer {
            width,
            height,
            settings,
            display: display_model,
            encoder: Encoder::new(display.transfer),
            tone,
            samples: vec![f32::NEG_INFINITY; sw * height.div_ceil(step)],
            step,
            bufs: (0..bands_n)
                .map(|_| BandBuf::new(width, sw, tone_scratch))
                .collect(),
            isa: Isa::detect(),
            analysed: false,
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
        self.analysed = false;
    }

    /// The instruction set of the pixel passes.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Chooses the instruction set of the pixel passes (`Isa::Scalar`: the per-pixel
    /// references). Errors when this CPU cannot run it.
    pub fn set_isa(&mut self, isa: Isa) -> Result<(), PipelineError> {
        if !isa.is_supported() {
            return Err(PipelineError::value(
                "isa",
                format!("{} is not supported by this CPU", isa.name()),
            ));
        }
        self.isa = isa;
        Ok(())
    }

    /// The final step's per-frame constants: the mesopic dimming of the viewer's state and
    /// the display's luminance row (for the gamut map).
    fn finish_k(&self, view: &View) -> kernel::FinishK {
        let s = &self.settings;
        kernel::FinishK {
            dim: s.mesopic_compression.factor(view.now.cones, s.scaling.rho) as f32,
            yw: self.display.luminance_row(),
        }
    }

    fn kernel(&self, view: &View, gains: [f64; 3]) -> Result<Kernel, PipelineError> {
        let s = &self.settings;
        // One pupil for both renderings: the one for the scene in view (the goal's adapting
        // luminance). The pupil settles to a change of light within seconds, the neural
        // adaptation `l(t)` takes minutes (docs/model.md, "Pupil").
        let area = s.pupil.area_mm2(view.goal.cones, s.scaling.rho);
        let rendering = |t: &Thresholds| -> Result<Rendering, PipelineError> {
            Ok(Rendering {
                cones: ScaleF32::new(&s.scaling, t.cones)?,
                rods: ScaleF32::new(&s.scaling, t.rods)?,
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
            purkinje: PurkinjeF32::new(&s.purkinje, area)?,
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
        self.render_with(lmsr, Luminance::Plane(y), mask, view, dt_s, out)
    }

    /// [`Renderer::render`] with the photopic luminance given as a plane or computed from L
    /// and M in the pixel kernels ([`Luminance::FromLm`]: no Y plane needed, one plane less
    /// read per pass). Allocates nothing.
    pub fn render_with(
        &mut self,
        lmsr: &Rgbp<f32>,
        y: Luminance<'_>,
        mask: &Plane<u8>,
        view: &View,
        dt_s: Option<f64>,
        out: Output<'_>,
    ) -> Result<RenderReport, PipelineError> {
        let (w, h) = (self.width, self.height);
        let (y_plane, yw): (&[f32], Option<[f32; 2]>) = match y {
            Luminance::Plane(p) => {
                if (p.width(), p.height()) != (w, h) {
                    return Err(PipelineError::geometry(
                        "y",
                        format!(
                            "{}x{}, but the renderer was made for {w}x{h}",
                            p.width(),
                            p.height()
                        ),
                    ));
                }
                (p.data(), None)
            }
            Luminance::FromLm(pw) => {
                if !(pw.l.is_finite() && pw.m.is_finite()) {
                    return Err(PipelineError::value(
                        "photopic weights",
                        format!("({}, {}); expected finite numbers", pw.l, pw.m),
                    ));
                }
                (&[], Some([pw.l, pw.m]))
            }
        };
        for (name, pw, ph) in [
            ("lmsr", lmsr.width(), lmsr.height()),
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
        let frame = kernel::Frame::new(&kernel);
        let threads = self.settings.threads;
        let rows = bands::rows_per_band(h, threads);
        let isa = self.isa;
        let step = self.step;
        let sw = w.div_ceil(step);
        let planes = [
            lmsr.planes[0].data(),
            lmsr.planes[1].data(),
            lmsr.planes[2].data(),
            lmsr.planes[3].data(),
            y_plane,
        ];
        let mask_data = mask.data();

        // Pass 1: the luminance at l(inf) on the tone mapper's samples, and their statistics.
        let mut jobs: heapless::Vec<Pass1<'_>, { bands::MAX_BANDS }> = heapless::Vec::new();
        let mut rest: &mut [f32] = &mut self.samples;
        for (i, buf) in self.bufs.iter_mut().enumerate() {
            let (y0, y1) = ((i * rows).min(h), ((i + 1) * rows).min(h));
            let (s0, s1) = (y0.div_ceil(step), y1.div_ceil(step));
            let (mine, tail) = std::mem::take(&mut rest).split_at_mut((s1 - s0) * sw);
            rest = tail;
            // Cannot fail: one job per band, at most MAX_BANDS bands.
            let _ = jobs.push(Pass1 {
                rows: y0..y1,
                first_sample_row: s0,
                samples: mine,
                buf,
                stats: ToneStats::default(),
            });
        }
        bands::run(&mut jobs, threads, |job| {
            let n_rows = job.samples.len() / sw.max(1);
            for k in 0..n_rows {
                let yy = (job.first_sample_row + k) * step;
                debug_assert!(job.rows.contains(&yy));
                let r = yy * w..(yy + 1) * w;
                let buf = &mut *job.buf;
                let n_planes = if yw.is_some() { 4 } else { 5 };
                for (dst, src) in buf.samp.iter_mut().zip(planes).take(n_planes) {
                    kernel::gather_every(isa, &src[r.clone()], step, dst);
                }
                kernel::gather_every_u8(isa, &mask_data[r.clone()], step, &mut buf.samp_mask);
                let out = &mut job.samples[k * sw..(k + 1) * sw];
                let [a, b, c, d, e] = &buf.samp;
                kernel::log_row(
                    isa,
                    &kernel,
                    &frame,
                    kernel::RowIn {
                        lmsry: [a, b, c, d, if yw.is_some() { &[] } else { e }],
                        mask: &buf.samp_mask,
                        yw,
                    },
                    out,
                );
                kernel::row_stats(isa, out, &mut job.stats);
            }
        });
        let mut stats = ToneStats::default();
        for j in &jobs {
            stats.merge(&j.stats);
        }
        drop(jobs);

        // The tone mapper's analysis (Durand: splat, blur, base range, temporal anchors).
        self.tone.analyse(&ToneInput {
            width: w,
            height: h,
            samples: &self.samples,
            step,
            stats,
            dt_s,
            threads,
        });
        self.analysed = true;

        // Pass 2, per row: Algorithm 1 and kappa, the tone mapper's gains, f_t, the gamut
        // mapping, the mask, the encoder.
        let fin = self.finish_k(view);
        let tone: &dyn ToneMap = &*self.tone;
        let encoder = &self.encoder;
        let mut jobs: heapless::Vec<Pass2<'_>, { bands::MAX_BANDS }> = heapless::Vec::new();
        match out {
            Output::Rgb8(o) => {
                for (i, (chunk, buf)) in o.chunks_mut(3 * rows * w).zip(&mut self.bufs).enumerate()
                {
                    let y0 = i * rows;
                    let _ = jobs.push(Pass2 {
                        rows: y0..(y0 + rows).min(h),
                        out: OutBand::Rgb8(chunk),
                        buf,
                        acc: kernel::RowAcc::default(),
                        saturated: 0,
                    });
                }
            }
            Output::Linear(o) => {
                for (i, (chunk, buf)) in o.chunks_mut(3 * rows * w).zip(&mut self.bufs).enumerate()
                {
                    let y0 = i * rows;
                    let _ = jobs.push(Pass2 {
                        rows: y0..(y0 + rows).min(h),
                        out: OutBand::Linear(chunk),
                        buf,
                        acc: kernel::RowAcc::default(),
                        saturated: 0,
                    });
                }
            }
        }
        bands::run(&mut jobs, threads, |job| {
            let y0 = job.rows.start;
            for yy in job.rows.clone() {
                let r = yy * w..(yy + 1) * w;
                let buf = &mut *job.buf;
                let mrow = &mask_data[r.clone()];
                let inp = kernel::RowIn {
                    lmsry: planes.map(|p| if p.is_empty() { p } else { &p[r.clone()] }),
                    mask: mrow,
                    yw,
                };
                let acc = buf.kernel_row(isa, &kernel, &frame, tone, yy, inp);
                job.acc.visible += acc.visible;
                job.acc.kappa_sum += acc.kappa_sum;
                let (fin_in, lin) = buf.finish_in(mrow);
                let o = (yy - y0) * 3 * w..(yy - y0 + 1) * 3 * w;
                job.saturated += match &mut job.out {
                    OutBand::Rgb8(out) => {
                        kernel::finish_rgb8(isa, &fin, fin_in, encoder, lin, &mut out[o])
                    }
                    OutBand::Linear(out) => kernel::finish_linear(isa, &fin, fin_in, &mut out[o]),
                };
            }
        });
        let mut report = RenderReport {
            white_gains: gains,
            ..RenderReport::default()
        };
        let mut kappa_sum = 0.0;
        for j in &jobs {
            report.visible_pixels += j.acc.visible;
            report.saturated_pixels += j.saturated;
            kappa_sum += j.acc.kappa_sum;
        }
        if report.visible_pixels > 0 {
            report.kappa_mean = kappa_sum / report.visible_pixels as f64;
        }
        Ok(report)
    }

    /// Whether [`Renderer::begin_rows`] can run: the tone mapper holds an analysis and the
    /// white balance needs no look at the frame.
    pub(crate) fn rows_ready(&self) -> bool {
        self.analysed && self.settings.white_balance.mode != WhiteBalance::GreyWorld
    }

    /// Prepares the fused pass (`crate::fused`): rows rendered one at a time as the merge
    /// produces them, with the tone mapper's analysis of the previous frame, while each row's
    /// tone samples are kept for [`Renderer::end_rows`] to analyse for the next frame. Returns
    /// `None` when the pass cannot run: no analysis yet (a first frame, after `reset`), or a
    /// grey-world white balance (its gains need the whole frame first). Bands of
    /// `rows_per_band` rows; Y from L and M with `weights`.
    pub(crate) fn begin_rows(
        &mut self,
        view: &View,
        weights: PhotopicWeights,
        rows_per_band: usize,
    ) -> Result<
        Option<(
            RenderRows<'_>,
            heapless::Vec<RowBand<'_>, { bands::MAX_BANDS }>,
        )>,
        PipelineError,
    > {
        let wb = self.settings.white_balance;
        let gains = match wb.mode {
            WhiteBalance::Reference => self.display.reference_gains(),
            WhiteBalance::Fixed(e) => self
                .display
                .gains(e, wb.degree)
                .unwrap_or(self.display.reference_gains()),
            WhiteBalance::GreyWorld => return Ok(None),
        };
        if !self.analysed {
            return Ok(None);
        }
        if !(weights.l.is_finite() && weights.m.is_finite()) {
            return Err(PipelineError::value(
                "photopic weights",
                format!("({}, {}); expected finite numbers", weights.l, weights.m),
            ));
        }
        let (w, h, step) = (self.width, self.height, self.step);
        let sw = w.div_ceil(step);
        let rows = rows_per_band.max(1);
        if h.div_ceil(rows) > self.bufs.len() {
            return Err(PipelineError::value(
                "rows_per_band",
                format!("{rows}: more bands than the renderer has row buffers"),
            ));
        }
        let kernel = self.kernel(view, gains)?;
        let frame = kernel::Frame::new(&kernel);
        let fin = self.finish_k(view);
        let mut parts = heapless::Vec::new();
        let mut rest: &mut [f32] = &mut self.samples;
        for (i, buf) in self.bufs.iter_mut().enumerate().take(h.div_ceil(rows)) {
            let (y0, y1) = ((i * rows).min(h), ((i + 1) * rows).min(h));
            let (s0, s1) = (y0.div_ceil(step), y1.div_ceil(step));
            let (mine, tail) = std::mem::take(&mut rest).split_at_mut((s1 - s0) * sw);
            rest = tail;
            // Cannot fail: at most `bufs.len()` <= MAX_BANDS bands.
            let _ = parts.push(RowBand {
                buf,
                samples: mine,
                first_sample_row: s0,
                stats: ToneStats::default(),
                acc: kernel::RowAcc::default(),
                saturated: 0,
            });
        }
        Ok(Some((
            RenderRows {
                kernel,
                frame,
                fin,
                tone: &*self.tone,
                encoder: &self.encoder,
                isa: self.isa,
                step,
                sw,
                yw: [weights.l, weights.m],
            },
            parts,
        )))
    }

    /// Ends a fused pass: analyses the tone samples its rows kept (`stats` merged over its
    /// bands) for the next frame. `dt_s` as in [`Renderer::render`].
    pub(crate) fn end_rows(&mut self, stats: ToneStats, dt_s: Option<f64>) {
        self.tone.analyse(&ToneInput {
            width: self.width,
            height: self.height,
            samples: &self.samples,
            step: self.step,
            stats,
            dt_s,
            threads: self.settings.threads,
        });
        self.analysed = true;
    }
}

/// One frame of the fused pass, from [`Renderer::begin_rows`]: every per-frame constant, and
/// the tone mapper holding the previous frame's analysis.
pub(crate) struct RenderRows<'a> {
    kernel: Kernel,
    frame: kernel::Frame,
    fin: kernel::FinishK,
    tone: &'a dyn ToneMap,
    encoder: &'a Encoder,
    isa: Isa,
    step: usize,
    sw: usize,
    yw: [f32; 2],
}

/// One band's share of a fused pass: the renderer's row buffers of the band, its rows of the
/// tone samples, and what its rows counted.
pub(crate) struct RowBand<'a> {
    buf: &'a mut BandBuf,
    samples: &'a mut [f32],
    first_sample_row: usize,
    /// The tone statistics of the band's samples.
    pub(crate) stats: ToneStats,
    /// Visible pixels and their kappa sum.
    pub(crate) acc: kernel::RowAcc,
    /// Saturated pixels (rendered white).
    pub(crate) saturated: u64,
}

impl RenderRows<'_> {
    /// Renders row `yy` (its L, M, S, R and mask rows) into `out` (the row's `3 width` RGB8
    /// bytes): pass 2 of [`Renderer::render_with`] for one row, the same bits; on the tone
    /// mapper's sample rows, also keeps every `step`-th log luminance (pass 1's samples, the
    /// same numbers: the same kernel computes both) and their statistics.
    // Not inlined: one call per row, and `tools/bench/callgrind.sh` attributes the fused
    // pass's instructions to its parts by these functions.
    #[inline(never)]
    pub(crate) fn row(
        &self,
        band: &mut RowBand<'_>,
        yy: usize,
        lmsr: [&[f32]; 4],
        mask: &[u8],
        out: &mut [u8],
    ) {
        let isa = self.isa;
        let buf = &mut *band.buf;
        let [l, m, s, r] = lmsr;
        let inp = kernel::RowIn {
            lmsry: [l, m, s, r, &[]],
            mask,
            yw: Some(self.yw),
        };
        let acc = buf.kernel_row(isa, &self.kernel, &self.frame, self.tone, yy, inp);
        band.acc.visible += acc.visible;
        band.acc.kappa_sum += acc.kappa_sum;
        if yy.is_multiple_of(self.step) {
            let k = yy / self.step - band.first_sample_row;
            let dst = &mut band.samples[k * self.sw..(k + 1) * self.sw];
            kernel::gather_every(isa, &buf.log, self.step, dst);
            kernel::row_stats(isa, dst, &mut band.stats);
        }
        let (fin_in, lin) = buf.finish_in(mask);
        band.saturated += kernel::finish_rgb8(isa, &self.fin, fin_in, self.encoder, lin, out);
    }
}

#[cfg(test)]
// Tests build planes pixel by pixel and channel by channel: indices read clearer.
#[allow(clippy::needless_range_loop)]
mod tests;
