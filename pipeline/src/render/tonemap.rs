//! Tone mapping, `hdrToLdr` of Algorithm 1 (model.md section 8), behind the [`ToneMap`] trait.
//!
//! Every operator maps luminance and scales the pixel's RGB by one gain (`ldr = gain * hdr`),
//! so hue is kept and the video rule needs only luminances (see [`super::brightness`]). An
//! operator sees a frame twice: [`ToneMap::analyse`] gathers its statistics (allocation-free,
//! buffers made in the constructor), then [`ToneMap::gains_row`] gives the gains of one row
//! (read-only, so row bands run in parallel).
//!
//! - [`NoTone`] (`none`): `gain = 1 / peak_luminance`, the scene's cd/m^2 shown 1:1 up to the
//!   display's peak.
//! - [`Reinhard`] (`reinhard`): the global operator of Reinhard et al. 2002, `Ld = Ls / (1 +
//!   Ls)`, `Ls = key L / L_avg`, `L_avg` the log-average luminance.
//! - [`super::durand::Durand`] (`durand`, the default): Durand & Dorsey 2002 with a bilateral
//!   grid.
//!
//! Temporal stability. Each operator's frame statistic (Reinhard's log-average, Durand's base
//! range) is an [`Anchor`]: an exponential filter in log10 units with time constant `tau_s`
//! over the real time between frames, so sensor noise does not make a static scene flicker.
//! A frame with no time step (a still, or the first frame) sets the anchor directly.

use crate::error::PipelineError;
use crate::isa::Isa;

/// Per-frame statistics of the tone mapper's input, gathered by the render pass that writes
/// it (so the tone mapper needs no pass of its own to find them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToneStats {
    /// Smallest and largest finite log10 luminance (meaningless when `count == 0`).
    pub log_min: f32,
    pub log_max: f32,
    /// Sum of the finite log10 luminances, and how many there are.
    pub log_sum: f64,
    pub count: u64,
}

impl Default for ToneStats {
    fn default() -> Self {
        ToneStats {
            log_min: f32::INFINITY,
            log_max: f32::NEG_INFINITY,
            log_sum: 0.0,
            count: 0,
        }
    }
}

impl ToneStats {
    /// Adds one finite log10 luminance.
    #[inline(always)]
    pub fn add(&mut self, v: f32) {
        self.log_min = self.log_min.min(v);
        self.log_max = self.log_max.max(v);
        self.log_sum += f64::from(v);
        self.count += 1;
    }
    /// Merges another band's statistics.
    pub fn merge(&mut self, o: &ToneStats) {
        self.log_min = self.log_min.min(o.log_min);
        self.log_max = self.log_max.max(o.log_max);
        self.log_sum += o.log_sum;
        self.count += o.count;
    }
}

/// One frame as a tone mapper's analysis sees it: the log10 luminance of a regular subsample
/// of the pixels (every `step`-th pixel of every `step`-th row, the step the tone mapper asks
/// for with [`ToneMap::sample_step`]), `-inf` where a pixel takes no part (black, below
/// threshold, saturated), and their statistics.
#[derive(Debug, Clone, Copy)]
pub struct ToneInput<'a> {
    /// The frame's size in pixels.
    pub width: usize,
    pub height: usize,
    /// `samples[sy * sample_width + sx]` is pixel `(sx * step, sy * step)`, with
    /// `sample_width = ceil(width / step)` and `ceil(height / step)` rows.
    pub samples: &'a [f32],
    pub step: usize,
    /// Statistics of the finite samples.
    pub stats: ToneStats,
    /// Real time since the previous frame, s; `None` for a still or after a reset: the
    /// temporal filters then take this frame's statistics as they are.
    pub dt_s: Option<f64>,
    /// Row bands for rayon (1 = serial, no rayon call).
    pub threads: usize,
}

impl ToneInput<'_> {
    /// Samples per row.
    pub fn sample_width(&self) -> usize {
        self.width.div_ceil(self.step)
    }
}

/// A tone-mapping operator (`hdrToLdr`).
pub trait ToneMap: Send + Sync + std::fmt::Debug {
    /// The command-line name.
    fn name(&self) -> &'static str;
    /// The subsampling step of the analysis input (1 = every pixel).
    fn sample_step(&self) -> usize;
    /// Gathers this frame's statistics. Allocates nothing.
    fn analyse(&mut self, input: &ToneInput<'_>);
    /// Length of the per-band scratch that [`ToneMap::gains_row`] needs (made once by the
    /// caller).
    fn scratch_len(&self) -> usize {
        0
    }
    /// Writes the gains of row `y` (`lum` and `log_lum` are that row at full resolution) with
    /// the instruction set `isa` (`Scalar`: the per-pixel reference). Allocates nothing.
    fn gains_row(
        &self,
        isa: Isa,
        y: usize,
        lum: &[f32],
        log_lum: &[f32],
        scratch: &mut [f32],
        out: &mut [f32],
    );
    /// Forgets the temporal state (e.g. after a scene cut).
    fn reset(&mut self);
}

/// The analysis step of the global operators. Why 2: their only statistic is the
/// log-average, and a quarter of the pixels of a frame (a quarter million at 1320x736) gives
/// it to far better than an 8-bit code; the renderer then evaluates Algorithm 1 for the
/// analysis on a quarter of the pixels only.
pub const GLOBAL_SAMPLE_STEP: usize = 2;

/// An exponential filter in log10 units over real time (the temporally stable normalisation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchor {
    /// Time constant, s (0 = no smoothing).
    pub tau_s: f64,
    value: Option<f64>,
}

impl Anchor {
    pub fn new(tau_s: f64) -> Anchor {
        Anchor { tau_s, value: None }
    }
    /// Moves toward `x` over `dt_s` (exact weight `1 - exp(-dt / tau)`); `None`, a first
    /// value, or a non-finite `x` handling: `None` sets, non-finite `x` is ignored.
    pub fn update(&mut self, x: f64, dt_s: Option<f64>) -> f64 {
        if !x.is_finite() {
            return self.value.unwrap_or(0.0);
        }
        let v = match (self.value, dt_s) {
            (Some(v), Some(dt)) if self.tau_s > 0.0 && dt.is_finite() && dt >= 0.0 => {
                v + -(-dt / self.tau_s).exp_m1() * (x - v)
            }
            _ => x,
        };
        self.value = Some(v);
        v
    }
    /// The current value.
    pub fn value(&self) -> Option<f64> {
        self.value
    }
    pub fn reset(&mut self) {
        self.value = None;
    }
}

/// Why 0.5 s: long enough to average 15 frames of sensor noise at 30 fps (a 1/sqrt(15)
/// reduction of the anchor's jitter), short next to the adaptation time courses (cones take
/// minutes), so a real change of the scene is followed within a second or two.
pub const DEFAULT_TAU_S: f64 = 0.5;

pub(crate) fn check_tau(tau_s: f64) -> Result<(), PipelineError> {
    if tau_s.is_finite() && tau_s >= 0.0 {
        Ok(())
    } else {
        Err(PipelineError::value(
            "tonemap.tau_s",
            format!("{tau_s}; expected a time constant >= 0 s"),
        ))
    }
}

/// `none`: no compression, `gain = 1 / peak_luminance`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoTone {
    gain: f32,
}

impl NoTone {
    pub fn new(peak_luminance: f64) -> Result<NoTone, PipelineError> {
        if !(peak_luminance.is_finite() && peak_luminance > 0.0) {
            return Err(PipelineError::value(
                "display.peak_luminance",
                format!("{peak_luminance}; expected a positive cd/m^2"),
            ));
        }
        Ok(NoTone {
            gain: (1.0 / peak_luminance) as f32,
        })
    }
}

impl ToneMap for NoTone {
    fn name(&self) -> &'static str {
        "none"
    }
    fn sample_step(&self) -> usize {
        GLOBAL_SAMPLE_STEP
    }
    fn analyse(&mut self, _input: &ToneInput<'_>) {}
    fn gains_row(
        &self,
        _isa: Isa,
        _y: usize,
        _lum: &[f32],
        _log_lum: &[f32],
        _scratch: &mut [f32],
        out: &mut [f32],
    ) {
        out.fill(self.gain);
    }
    fn reset(&mut self) {}
}

/// Settings of [`Reinhard`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReinhardParams {
    /// The key `a`: where the log-average luminance lands before compression (0.18, Reinhard
    /// et al.'s "normal-key" value).
    pub key: f64,
    /// Time constant of the log-average's temporal filter, s.
    pub tau_s: f64,
}

impl Default for ReinhardParams {
    fn default() -> Self {
        ReinhardParams {
            key: 0.18,
            tau_s: DEFAULT_TAU_S,
        }
    }
}

/// Reinhard et al. 2002, global: `Ld = Ls / (1 + Ls)`, `Ls = key L / L_avg`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reinhard {
    params: ReinhardParams,
    anchor: Anchor,
    /// `key / L_avg` of this frame.
    scale: f32,
}

impl Reinhard {
    pub fn new(params: ReinhardParams) -> Result<Reinhard, PipelineError> {
        if !(params.key.is_finite() && params.key > 0.0) {
            return Err(PipelineError::value(
                "tonemap.key",
                format!("{}; expected a positive key", params.key),
            ));
        }
        check_tau(params.tau_s)?;
        Ok(Reinhard {
            params,
            anchor: Anchor::new(params.tau_s),
            scale: 0.0,
        })
    }
}

impl ToneMap for Reinhard {
    fn name(&self) -> &'static str {
        "reinhard"
    }
    fn sample_step(&self) -> usize {
        GLOBAL_SAMPLE_STEP
    }
    fn analyse(&mut self, input: &ToneInput<'_>) {
        if input.stats.count == 0 {
            return;
        }
        let mean = input.stats.log_sum / input.stats.count as f64;
        let a = self.anchor.update(mean, input.dt_s);
        self.scale = (self.params.key / 10f64.powf(a)) as f32;
    }
    fn gains_row(
        &self,
        _isa: Isa,
        _y: usize,
        lum: &[f32],
        _log_lum: &[f32],
        _scratch: &mut [f32],
        out: &mut [f32],
    ) {
        // Plain lane loop: it vectorises in any build.
        let s = self.scale;
        for (g, &l) in out.iter_mut().zip(lum) {
            *g = s / (1.0 + s * l.max(0.0));
        }
    }
    fn reset(&mut self) {
        self.anchor.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn anchor_filters_with_the_exact_weight() {
        let mut a = Anchor::new(1.0);
        assert_eq!(a.update(2.0, Some(0.1)), 2.0); // first value sets
                                                   // One time constant later: 1 - e^-1 of the way.
        let v = a.update(3.0, Some(1.0));
        assert!((v - (2.0 + (1.0 - (-1f64).exp()))).abs() < 1e-12);
        assert_eq!(a.update(5.0, None), 5.0); // a still resets
        assert_eq!(a.update(f64::NAN, Some(1.0)), 5.0);
        let mut none = Anchor::new(0.0);
        none.update(1.0, Some(0.1));
        assert_eq!(none.update(4.0, Some(0.1)), 4.0);
    }

    #[test]
    fn reinhard_maps_the_log_average_to_key_over_one_plus_key() {
        // Two pixels at 10 and 1000 cd/m^2: log-average 100; L = 100 -> Ls = 0.18,
        // Ld = 0.18 / 1.18, gain = Ld / 100.
        let lum = [10.0f32, 1000.0, 100.0];
        let log = [1.0f32, 3.0, f32::NEG_INFINITY];
        let mut stats = ToneStats::default();
        stats.add(1.0);
        stats.add(3.0);
        let input = ToneInput {
            width: 3,
            height: 1,
            samples: &log,
            step: 1,
            stats,
            dt_s: None,
            threads: 1,
        };
        let mut r = Reinhard::new(ReinhardParams::default()).unwrap();
        r.analyse(&input);
        let mut g = [0.0f32; 3];
        r.gains_row(Isa::detect(), 0, &lum, &log, &mut [], &mut g);
        let want = 0.18 / 1.18 / 100.0;
        assert!((g[2] / want - 1.0).abs() < 1e-5, "{g:?}");
        // Monotonic output luminance, below 1.
        assert!(g[0] * 10.0 < g[2] * 100.0 && g[2] * 100.0 < g[1] * 1000.0 && g[1] * 1000.0 < 1.0);
        assert!(Reinhard::new(ReinhardParams {
            key: 0.0,
            ..Default::default()
        })
        .is_err());
        let mut n = NoTone::new(200.0).unwrap();
        n.analyse(&input);
        n.gains_row(Isa::detect(), 0, &lum, &log, &mut [], &mut g);
        assert_eq!(g, [0.005; 3]);
        assert!(NoTone::new(-1.0).is_err());
    }
}
