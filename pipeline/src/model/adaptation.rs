//! Light and dark adaptation (paper section 5, model.md section 6): the viewer's state (the
//! minimum perceptible luminance of cones and rods), the per-frame goal from a log10 histogram
//! (Eq. 17-19) and the time step toward it (Eq. 12-16, 20).
//!
//! - [`AdaptationParams`]: every constant, `Default` = the paper's values.
//! - [`GoalHistogram`]: allocated once per class, reused every frame (`reset`/`add`/`goal`
//!   allocate nothing: the bins live in a fixed-capacity `heapless::Vec`).
//! - [`AdaptationState`]: `l_cones` (cd/m^2) and `l_rods` (scotopic cd/m^2), with
//!   [`AdaptationState::advance`] (one frame of `dt` seconds) and
//!   [`AdaptationState::advance_to`] (from timestamps).
//!
//! The step. Eq. 20 is a discrete exponential filter on log10 thresholds with rate `r`; the
//! rate of dark adaptation depends on the current threshold (Eq. 13, 15:
//! `r = alpha a^beta`, `a = l rho / 2` in cd/m^2), that of light adaptation is fixed (Eq. 16).
//! Over a step of `T` seconds the weight is the exact `w = 1 - exp(-T r)` (Eq. 12 integrated
//! over the step), so long steps never overshoot. Because `r` changes as `l` moves, freezing
//! it for a whole long step (a timelapse frame of a minute) is not enough: the cone curve of a
//! 1e4 -> 1e-2 cd/m^2 step computed in one-minute frames would sit up to 0.63 log10 units away
//! from the same curve computed in one-second frames. So a dark-adaptation step is cut into
//! sub-steps that each move the threshold by at most `max_substep_log10` (0.02 decades), and
//! each sub-step's rate is taken at its midpoint (one predictor step). The result no longer
//! depends on the frame rate: one-minute frames stay within 1e-4 of 1/30 s frames. Setting
//! `max_substep_log10 = inf` and `midpoint_rate = false` gives Eq. 20 exactly as printed.
//!
//! Time steps come from frame timestamps times `time_scale` (accelerated adaptation, paper
//! 7.1). Absurd steps are clamped and counted in [`AdaptationReport`]: a negative or NaN `dt`
//! counts as 0, a `dt` over `max_step_s` (one hour, real time, before the time scale: longer
//! gaps are clock jumps or a paused stream, and an hour is longer than any time course the
//! model describes, rods settling in about 40 minutes) is cut to it.

use crate::error::PipelineError;

/// Largest number of histogram bins a [`GoalHistogram`] can hold (fixed capacity, no heap).
/// The defaults need 1521 (cones) and 1121 (rods).
pub const MAX_BINS: usize = 4096;

/// Hard cap on the sub-steps of one class in one frame: a safety net only (each sub-step
/// moves between 0.01 and 0.02 decades until the goal is near, so a full 12-decade jump takes
/// at most about 1,200); past it the rest of the frame is taken in one exact-weight step.
const MAX_SUBSTEPS: u32 = 100_000;

/// A photoreceptor class.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Class {
    /// Cones: thresholds and pixel values in photopic cd/m^2 (Y).
    Cones,
    /// Rods: thresholds and pixel values in scotopic cd/m^2 (R).
    Rods,
}

/// The constants of one class.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClassParams {
    /// alpha of Eq. 13 (dark-adaptation rate at a = 1 cd/m^2), 1/s.
    pub alpha: f64,
    /// beta of Eq. 13 (how the dark-adaptation rate falls with the adapting intensity).
    pub beta: f64,
    /// Fixed light-adaptation rate of Eq. 16, 1/s.
    pub light_rate: f64,
    /// Lower end of the working range (Hood & Finkelstein, paper section 4): the lowest
    /// threshold (Eq. 18-19), cd/m^2.
    pub working_min: f64,
    /// Upper end of the working range: the highest threshold is `working_max / rho` (Eq.
    /// 18-19), cd/m^2.
    pub working_max: f64,
}

/// Every constant of the adaptation model. `Default` is the paper's values (model.md 6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptationParams {
    /// Visible dynamic range: the window is `[l, l rho]`. 100 at an instant times 16 for the
    /// pupil (paper section 5.2): 1600.
    pub rho: f64,
    /// Cones: alpha 0.015203, beta -0.13432 (paper 5.1 fit), light rate 0.0091/s (Eq. 16),
    /// working range 1e-4 to 1e8 cd/m^2.
    pub cones: ClassParams,
    /// Rods: alpha 0.0017289, beta -0.20612, light rate 0.0025/s, working range 1e-6 to 1e2.
    pub rods: ClassParams,
    /// Factor on real time (accelerated adaptation, paper 7.1): 1 = real time.
    pub time_scale: f64,
    /// Scotopic/photopic ratio used when only Y is given (D65: 2.465, CIE 1951 V' x 1700 over
    /// CIE 1924 V x 683).
    pub scotopic_ratio: f64,
    /// Longest real time step, s; longer ones are cut to it and counted (one hour).
    pub max_step_s: f64,
    /// Largest move of a dark-adaptation sub-step, log10 units (0.02; inf = one step per frame).
    pub max_substep_log10: f64,
    /// Take each sub-step's dark-adaptation rate at its midpoint (true) or at its start (false,
    /// Eq. 15 as printed).
    pub midpoint_rate: bool,
    /// Histogram bin width, log10 units (Eq. 17: "find the minima within .01").
    pub bin_log10: f64,
}

impl Default for AdaptationParams {
    fn default() -> Self {
        AdaptationParams {
            rho: 1600.0,
            cones: ClassParams {
                alpha: 0.015203,
                beta: -0.13432,
                light_rate: 0.0091,
                working_min: 1e-4,
                working_max: 1e8,
            },
            rods: ClassParams {
                alpha: 0.0017289,
                beta: -0.20612,
                light_rate: 0.0025,
                working_min: 1e-6,
                working_max: 1e2,
            },
            time_scale: 1.0,
            scotopic_ratio: 2.465,
            max_step_s: 3600.0,
            max_substep_log10: 0.02,
            midpoint_rate: true,
            bin_log10: 0.01,
        }
    }
}

fn positive(field: &'static str, v: f64) -> Result<(), PipelineError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(PipelineError::value(
            field,
            format!("{v}; expected a finite positive number"),
        ))
    }
}

impl AdaptationParams {
    /// The constants of `class`.
    pub fn class(&self, class: Class) -> &ClassParams {
        match class {
            Class::Cones => &self.cones,
            Class::Rods => &self.rods,
        }
    }

    /// The threshold clamps of Eq. 18-19: `[working_min, working_max / rho]`.
    pub fn clamps(&self, class: Class) -> (f64, f64) {
        let c = self.class(class);
        (c.working_min, c.working_max / self.rho)
    }

    /// Checks every constant.
    pub fn validate(&self) -> Result<(), PipelineError> {
        if !(self.rho.is_finite() && self.rho > 1.0) {
            return Err(PipelineError::value(
                "rho",
                format!("{}; expected > 1", self.rho),
            ));
        }
        for (name, c) in [("cones", &self.cones), ("rods", &self.rods)] {
            positive(name, c.alpha)?;
            positive(name, c.light_rate)?;
            positive(name, c.working_min)?;
            if !c.beta.is_finite() {
                return Err(PipelineError::value(name, "beta must be finite"));
            }
            if !(c.working_max.is_finite() && c.working_max / self.rho > c.working_min) {
                return Err(PipelineError::value(
                    name,
                    format!(
                        "working range {}..{} is narrower than rho = {}",
                        c.working_min, c.working_max, self.rho
                    ),
                ));
            }
        }
        positive("time_scale", self.time_scale)?;
        positive("scotopic_ratio", self.scotopic_ratio)?;
        positive("max_step_s", self.max_step_s)?;
        if self.max_substep_log10.is_nan() || self.max_substep_log10 <= 0.0 {
            return Err(PipelineError::value(
                "max_substep_log10",
                format!(
                    "{}; expected > 0 (inf for one step per frame)",
                    self.max_substep_log10
                ),
            ));
        }
        positive("bin_log10", self.bin_log10)?;
        Ok(())
    }

    /// The rate (1/s) at which a threshold `l` moves toward a goal: dark adaptation (goal
    /// below `l`) `alpha (l rho / 2)^beta` (Eq. 13, 15), light adaptation the fixed rate of
    /// Eq. 16.
    pub fn rate(&self, class: Class, l: f64, goal: f64) -> f64 {
        let c = self.class(class);
        if goal < l {
            c.alpha * (l * self.rho * 0.5).powf(c.beta)
        } else {
            c.light_rate
        }
    }
}

/// A pair of thresholds: cones in cd/m^2, rods in scotopic cd/m^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Thresholds {
    pub cones: f64,
    pub rods: f64,
}

fn check_luminance(field: &'static str, v: f64) -> Result<(), PipelineError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(PipelineError::value(
            field,
            format!("{v}; expected a luminance > 0 cd/m^2"),
        ))
    }
}

impl Thresholds {
    /// The goal of a uniform field of photopic luminance `y` (cd/m^2) and scotopic luminance
    /// `r` (scotopic cd/m^2; `None`: `y` times the D65 ratio): the window `[l, l rho]` centred
    /// on the field in log units, `l = v / sqrt(rho)`, inside the clamps of Eq. 18-19.
    pub fn uniform_field(
        params: &AdaptationParams,
        y: f64,
        r: Option<f64>,
    ) -> Result<Self, PipelineError> {
        check_luminance("photopic luminance", y)?;
        let r = r.unwrap_or(y * params.scotopic_ratio);
        check_luminance("scotopic luminance", r)?;
        let s = params.rho.sqrt();
        let (c0, c1) = params.clamps(Class::Cones);
        let (r0, r1) = params.clamps(Class::Rods);
        Ok(Thresholds {
            cones: (y / s).clamp(c0, c1),
            rods: (r / s).clamp(r0, r1),
        })
    }
}

/// What the state has seen of its time steps: every clamp is counted here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct AdaptationReport {
    /// Frames advanced.
    pub steps: u64,
    /// Steps whose `dt` was negative (timestamps going backwards): taken as 0.
    pub negative_dt: u64,
    /// Steps whose `dt` was NaN: taken as 0 (+inf counts as capped).
    pub non_finite_dt: u64,
    /// Steps whose `dt` exceeded `max_step_s`: cut to it.
    pub capped_dt: u64,
    /// Goals that were not positive finite numbers: the class held its threshold.
    pub bad_goals: u64,
    /// Dark-adaptation sub-steps taken in all (a cost measure).
    pub substeps: u64,
}

/// The viewer's adaptation state: the current minimum perceptible luminance of each class.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptationState {
    /// Cone threshold, cd/m^2.
    pub l_cones: f64,
    /// Rod threshold, scotopic cd/m^2.
    pub l_rods: f64,
    /// Counts of clamped steps.
    pub report: AdaptationReport,
    /// Timestamp of the last [`AdaptationState::advance_to`], s.
    last_timestamp_s: Option<f64>,
}

impl AdaptationState {
    /// Fully adapted to a uniform field of `y` cd/m^2 (and `r` scotopic cd/m^2, default `y`
    /// times the D65 ratio 2.465): the thresholds are that field's goal.
    pub fn adapted_to(
        params: &AdaptationParams,
        y: f64,
        r: Option<f64>,
    ) -> Result<Self, PipelineError> {
        params.validate()?;
        let t = Thresholds::uniform_field(params, y, r)?;
        Ok(AdaptationState::from_thresholds(t))
    }

    /// Explicit thresholds (cd/m^2, scotopic cd/m^2), clamped into Eq. 18-19's ranges.
    pub fn explicit(
        params: &AdaptationParams,
        l_cones: f64,
        l_rods: f64,
    ) -> Result<Self, PipelineError> {
        params.validate()?;
        check_luminance("l_cones", l_cones)?;
        check_luminance("l_rods", l_rods)?;
        let (c0, c1) = params.clamps(Class::Cones);
        let (r0, r1) = params.clamps(Class::Rods);
        Ok(AdaptationState::from_thresholds(Thresholds {
            cones: l_cones.clamp(c0, c1),
            rods: l_rods.clamp(r0, r1),
        }))
    }

    fn from_thresholds(t: Thresholds) -> Self {
        AdaptationState {
            l_cones: t.cones,
            l_rods: t.rods,
            report: AdaptationReport::default(),
            last_timestamp_s: None,
        }
    }

    /// The current thresholds.
    pub fn thresholds(&self) -> Thresholds {
        Thresholds {
            cones: self.l_cones,
            rods: self.l_rods,
        }
    }

    /// The photopic luminance of the uniform field this state is adapted to,
    /// `l_cones sqrt(rho)` (cd/m^2): what sets the pupil.
    pub fn adapting_luminance(&self, params: &AdaptationParams) -> f64 {
        self.l_cones * params.rho.sqrt()
    }

    /// One frame of `dt_s` real seconds toward `goal` (clamped into Eq. 18-19's ranges).
    /// Negative, NaN and over-long steps are clamped and counted in `report`. `params` must
    /// be valid (see [`AdaptationParams::validate`]).
    pub fn advance(&mut self, params: &AdaptationParams, goal: Thresholds, dt_s: f64) {
        self.report.steps += 1;
        let dt = if dt_s.is_nan() {
            self.report.non_finite_dt += 1;
            0.0
        } else if dt_s < 0.0 {
            self.report.negative_dt += 1;
            0.0
        } else if dt_s > params.max_step_s {
            self.report.capped_dt += 1;
            params.max_step_s
        } else {
            dt_s
        };
        let t = dt * params.time_scale;
        if t <= 0.0 {
            return;
        }
        for class in [Class::Cones, Class::Rods] {
            let (lo, hi) = params.clamps(class);
            let (l, g) = match class {
                Class::Cones => (self.l_cones, goal.cones),
                Class::Rods => (self.l_rods, goal.rods),
            };
            if !(g.is_finite() && g > 0.0) {
                self.report.bad_goals += 1;
                continue;
            }
            let g = g.clamp(lo, hi);
            let (l_new, n) = step_class(params, class, l, g, t);
            self.report.substeps += u64::from(n);
            match class {
                Class::Cones => self.l_cones = l_new.clamp(lo, hi),
                Class::Rods => self.l_rods = l_new.clamp(lo, hi),
            }
        }
    }

    /// One frame at `timestamp_s` (seconds, any origin): `dt` is the time since the previous
    /// call (0 on the first call).
    pub fn advance_to(&mut self, params: &AdaptationParams, goal: Thresholds, timestamp_s: f64) {
        let dt = match self.last_timestamp_s {
            Some(prev) => timestamp_s - prev,
            None => 0.0,
        };
        if timestamp_s.is_finite() {
            self.last_timestamp_s = Some(timestamp_s);
        }
        self.advance(params, goal, dt);
    }
}

/// Moves threshold `l` toward goal `g` (both positive) over `t` seconds of model time; returns
/// the new threshold and the number of sub-steps.
fn step_class(params: &AdaptationParams, class: Class, l: f64, g: f64, t: f64) -> (f64, u32) {
    let xg = g.log10();
    let mut x = l.log10();
    if g >= l {
        // Light adaptation: a fixed rate, so one exact-weight step is exact for any t.
        let r = params.class(class).light_rate;
        x += -(-t * r).exp_m1() * (xg - x);
        return (10f64.powf(x), 1);
    }
    let rate = |x: f64| params.rate(class, 10f64.powf(x), g);
    let mut remaining = t;
    let mut n = 0u32;
    while remaining > 0.0 {
        let d = xg - x;
        if d == 0.0 {
            break;
        }
        let r0 = rate(x);
        let mut h = remaining;
        if n + 1 < MAX_SUBSTEPS {
            let limit = params.max_substep_log10 / (r0 * d.abs());
            if limit < h {
                h = limit;
            }
        }
        let r = if params.midpoint_rate {
            let predicted = x + -(-h * r0).exp_m1() * d;
            rate(0.5 * (x + predicted))
        } else {
            r0
        };
        x += -(-h * r).exp_m1() * d;
        n += 1;
        remaining = if h >= remaining { 0.0 } else { remaining - h };
    }
    (10f64.powf(x), n)
}

/// The goal threshold of one class from a frame's pixel values (Eq. 17): a histogram of
/// log10(v) in `bin_log10` bins; a window of `round(log10(rho) / bin)` bins slides over it;
/// the goal is the window position holding the most pixels. When several positions tie, the
/// longest run of tied positions wins (the first of equally long runs), and the goal is that
/// run's middle: for a uniform field, the window centred on the field in log units, i.e. the
/// field over sqrt(rho) (within half a bin, 0.005 decades). Then the clamps of Eq. 18-19.
///
/// Range: window positions (lower edges) cover `[clamp_min / sqrt(rho), clamp_max sqrt(rho)]`,
/// so the bins cover `[clamp_min / sqrt(rho), clamp_max rho sqrt(rho)]`: wide enough that the
/// clamps, not the histogram's edge, stop the goal, so a uniform field's goal is exactly
/// `clamp(v / sqrt(rho))` everywhere. Values outside the bins count in the end bins.
///
/// Zero, negative and NaN values and saturated pixels are left out of the count. A frame with
/// no counted pixel has the goal `clamp_min` (darkness) unless it holds more saturated than
/// zero pixels (`clamp_max`).
#[derive(Debug, Clone)]
pub struct GoalHistogram {
    bins: heapless::Vec<u32, MAX_BINS>,
    lo_log10: f64,
    inv_bin: f64,
    bin_log10: f64,
    window: usize,
    half_window_log10: f64,
    clamp_min: f64,
    clamp_max: f64,
    counted: u64,
    zeros: u64,
    saturated: u64,
}

/// `log10(x)` for positive normal `x`, absolute error below 1e-5 decades: the exponent plus
/// a degree-5 polynomial of the mantissa (a least-squares fit of log2(1 + t) on Chebyshev
/// nodes of [0, 1], error 1.5e-5 in log2, plus the f32 rounding of exponent + fraction near
/// 2^±126). No division, no select: the cheapest log that bins
/// values into 0.01-decade bins without visible error (0.1% of a bin), for the goal
/// histograms' two values per sampled pixel. Not monotonic across an octave boundary by up to
/// 1e-5 decades, which a histogram cannot notice.
#[inline(always)]
pub fn log10_for_bins(x: f32) -> f32 {
    // The fit's coefficients, lowest degree first (numpy lstsq, 2000 Chebyshev nodes).
    const C: [f32; 6] = [
        1.435_410_6e-5,
        1.441_592_7,
        -0.707_256_4,
        0.411_566_8,
        -0.189_836_4,
        0.043_929_57,
    ];
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let t = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000) - 1.0;
    let p = C[0] + t * (C[1] + t * (C[2] + t * (C[3] + t * (C[4] + t * C[5]))));
    (e as f32 + p) * std::f32::consts::LOG10_2
}

/// The bin of a pixel value in a [`GoalHistogram`] (from [`GoalHistogram::binner`]):
/// `Copy`, branch-free, so a loop over it vectorises. Index `saturated` and `zeros` (just past
/// the last bin) stand for the pixels left out of the count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Binner {
    lo_log10: f32,
    inv_bin: f32,
    last: f32,
    /// Index of the saturated pixels (the bin count).
    pub saturated: u32,
    /// Index of the zero, negative and NaN pixels (the bin count + 1).
    pub zeros: u32,
}

impl Binner {
    /// The index of `v` (`saturated` when the mask says so or `v` is +inf; `zeros` for zero,
    /// negative and NaN values; else the bin of log10(v), the end bins taking the values
    /// outside the range).
    ///
    /// In f32, with [`log10_for_bins`] (error below 1e-5 decades, 0.1% of a 0.01-decade
    /// bin) instead of libm's f64 log10, which was half of the whole frame's instructions
    /// (docs/perf.md, callgrind). The position's own rounding (lg - lo is at most ~20, an f32
    /// ulp of 2e-6, times 100 bins per decade) moves a bin edge by 2e-4 of a bin. Subnormals,
    /// which the fast log does not handle, sit far below every class's working range: bin 0.
    #[inline(always)]
    pub fn index(&self, v: f32, saturated: bool) -> u32 {
        // Bits of +inf and of f32::MIN_POSITIVE. On the bits as i32, every class of value is
        // one integer compare: > 0 and < INF are the positive finite values (subnormals
        // included), INF is +inf; the rest (zeros, negatives with the sign bit, NaNs) are
        // left out. Integer compares and selects gave the same bins as the f32 compares that
        // were here before (test `the_bit_classes_give_the_f32_compares_bins`) in fewer
        // vector instructions, and the log's input needs no select: every bit pattern
        // clamped below at MIN_POSITIVE has a finite `log10_for_bins`.
        const INF: i32 = 0x7f80_0000;
        const MIN_POS: i32 = 0x0080_0000;
        let (sat, zeros) = (self.saturated as i32, self.zeros as i32);
        let b = v.to_bits() as i32;
        let x = f32::from_bits(if b > MIN_POS { b } else { MIN_POS } as u32);
        let pos = (log10_for_bins(x) - self.lo_log10) * self.inv_bin;
        let pos = if pos > 0.0 { pos } else { 0.0 };
        let pos = if pos < self.last { pos } else { self.last };
        // SAFETY: `pos` is finite (a finite log of any bit pattern, clamped) and in
        // [0, last], so it fits an i32. The checked `as` cast (saturating, NaN to 0) did not
        // vectorise: LLVM expanded it to a scalar compare and convert per lane.
        let i = unsafe { pos.to_int_unchecked::<i32>() };
        let left_out = if b == INF { sat } else { zeros };
        let i = if b > 0 && b < INF { i } else { left_out };
        let i = if saturated { sat } else { i };
        i as u32
    }

    /// [`Binner::index`] as it was written before (f32 compares and selects): the test
    /// reference that the bit-class version gives the same bins.
    #[cfg(test)]
    pub(crate) fn index_f32_selects(&self, v: f32, saturated: bool) -> u32 {
        let (sat, zeros) = (self.saturated as f32, self.zeros as f32);
        let ok = v > 0.0 && v < f32::INFINITY;
        let x = if v > f32::MIN_POSITIVE {
            v
        } else {
            f32::MIN_POSITIVE
        };
        let x = if ok { x } else { 1.0 };
        let pos = (log10_for_bins(x) - self.lo_log10) * self.inv_bin;
        let pos = if pos > 0.0 { pos } else { 0.0 };
        let pos = if pos < self.last { pos } else { self.last };
        let left_out = if v == f32::INFINITY { sat } else { zeros };
        let i = if ok { pos } else { left_out };
        let i = if saturated { sat } else { i };
        i as u32
    }
}

impl GoalHistogram {
    /// A histogram for `class` with `params`' range, rho and bin width.
    pub fn new(params: &AdaptationParams, class: Class) -> Result<Self, PipelineError> {
        params.validate()?;
        let (clamp_min, clamp_max) = params.clamps(class);
        let w = params.rho.log10();
        let lo_log10 = clamp_min.log10() - 0.5 * w;
        let span = clamp_max.log10() + 1.5 * w - lo_log10;
        let n = (span / params.bin_log10).ceil() as usize;
        let window = (w / params.bin_log10).round() as usize;
        if n > MAX_BINS || window == 0 || window > n {
            return Err(PipelineError::value(
                "bin_log10",
                format!(
                    "{} decades in {} bins needs {n} bins (at most {MAX_BINS}, window {window})",
                    span, params.bin_log10
                ),
            ));
        }
        let mut bins = heapless::Vec::new();
        bins.resize(n, 0)
            .map_err(|_| PipelineError::value("bin_log10", "too many bins"))?;
        Ok(GoalHistogram {
            bins,
            lo_log10,
            inv_bin: 1.0 / params.bin_log10,
            bin_log10: params.bin_log10,
            window,
            half_window_log10: 0.5 * w,
            clamp_min,
            clamp_max,
            counted: 0,
            zeros: 0,
            saturated: 0,
        })
    }

    /// Empties the histogram for the next frame.
    pub fn reset(&mut self) {
        self.bins.iter_mut().for_each(|b| *b = 0);
        self.counted = 0;
        self.zeros = 0;
        self.saturated = 0;
    }

    /// Counts one pixel value (cd/m^2 or scotopic cd/m^2). Zero, negative and NaN values are
    /// left out (counted as zeros); +inf counts as saturated.
    #[inline]
    pub fn add(&mut self, v: f32) {
        let b = self.binner();
        let i = b.index(v, false) as usize;
        if i == b.zeros as usize {
            self.zeros += 1;
        } else if i == b.saturated as usize {
            self.saturated += 1;
        } else {
            self.bins[i] += 1;
            self.counted += 1;
        }
    }

    /// How this histogram bins a value: the per-pixel rule shared by [`GoalHistogram::add`]
    /// and the frame counter of [`super::goal_stats`], so both give the same bins.
    pub fn binner(&self) -> Binner {
        let n = self.bins.len();
        Binner {
            lo_log10: self.lo_log10 as f32,
            inv_bin: self.inv_bin as f32,
            last: (n - 1) as f32,
            saturated: n as u32,
            zeros: n as u32 + 1,
        }
    }

    /// Adds counts made elsewhere with [`GoalHistogram::binner`]'s indices: `counts` has
    /// `bins + 2` entries (the bins, then the saturated and the zero pixels).
    pub fn add_counts(&mut self, counts: &[u32]) -> Result<(), PipelineError> {
        let n = self.bins.len();
        if counts.len() != n + 2 {
            return Err(PipelineError::geometry(
                "goal histogram counts",
                format!(
                    "{} entries; this histogram takes {} bins + 2",
                    counts.len(),
                    n
                ),
            ));
        }
        // Two plain loops (the bins, then their sum), each of which vectorises.
        for (b, &c) in self.bins.iter_mut().zip(&counts[..n]) {
            *b += c;
        }
        self.counted += counts[..n].iter().map(|&c| u64::from(c)).sum::<u64>();
        self.saturated += u64::from(counts[n]);
        self.zeros += u64::from(counts[n + 1]);
        Ok(())
    }

    /// Notes a saturated pixel (left out of the count).
    #[inline]
    pub fn add_saturated(&mut self) {
        self.saturated += 1;
    }

    /// Counts every value of a plane.
    pub fn add_slice(&mut self, values: &[f32]) {
        for &v in values {
            self.add(v);
        }
    }

    /// Counts the values of a plane whose `saturated` flag is false.
    pub fn add_slice_masked(
        &mut self,
        values: &[f32],
        saturated: &[bool],
    ) -> Result<(), PipelineError> {
        if values.len() != saturated.len() {
            return Err(PipelineError::geometry(
                "saturation mask",
                format!("{} flags for {} values", saturated.len(), values.len()),
            ));
        }
        for (&v, &s) in values.iter().zip(saturated) {
            if s {
                self.add_saturated();
            } else {
                self.add(v);
            }
        }
        Ok(())
    }

    /// Pixels counted since the last reset.
    pub fn counted(&self) -> u64 {
        self.counted
    }
    /// Zero (or negative, NaN) pixels seen since the last reset.
    pub fn zeros(&self) -> u64 {
        self.zeros
    }
    /// Saturated pixels seen since the last reset.
    pub fn saturated(&self) -> u64 {
        self.saturated
    }

    /// The goal threshold (Eq. 17-19) of the values counted since the last reset.
    pub fn goal(&self) -> f64 {
        if self.counted == 0 {
            return if self.saturated > self.zeros {
                self.clamp_max
            } else {
                self.clamp_min
            };
        }
        let n = self.bins.len();
        let w = self.window;
        let positions = n - w + 1;
        // Pass 1: the largest window sum.
        let mut sum: u64 = self.bins[..w].iter().map(|&b| u64::from(b)).sum();
        let mut best = sum;
        for s in 1..positions {
            sum = sum + u64::from(self.bins[s + w - 1]) - u64::from(self.bins[s - 1]);
            best = best.max(sum);
        }
        // Pass 2: the longest run of positions holding `best` (the first of equal runs).
        let mut sum: u64 = self.bins[..w].iter().map(|&b| u64::from(b)).sum();
        let (mut run_start, mut run_len) = (0usize, 0usize);
        let (mut best_start, mut best_len) = (0usize, 0usize);
        for s in 0..positions {
            if s > 0 {
                sum = sum + u64::from(self.bins[s + w - 1]) - u64::from(self.bins[s - 1]);
            }
            if sum == best {
                if run_len == 0 {
                    run_start = s;
                }
                run_len += 1;
                if run_len > best_len {
                    best_start = run_start;
                    best_len = run_len;
                }
            } else {
                run_len = 0;
            }
        }
        let middle = best_start as f64 + 0.5 * (best_len - 1) as f64;
        // The window at `middle` spans bins [middle, middle + w): its centre in log10 units,
        // less half of log10(rho), is the lower edge of a window of exactly rho.
        let centre = self.lo_log10 + self.bin_log10 * (middle + 0.5 * w as f64);
        10f64
            .powf(centre - self.half_window_log10)
            .clamp(self.clamp_min, self.clamp_max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FPS: f64 = 30.0;

    #[test]
    fn the_binning_log_is_within_its_bound() {
        // Every octave from 1e-37 to 1e38, 4000 points each, and the octave edges.
        let mut worst = 0f64;
        for e in -122..126 {
            for k in 0..=4000 {
                let x = 2f64.powi(e) * (1.0 + k as f64 / 4000.0);
                let x32 = x as f32;
                let d = (f64::from(log10_for_bins(x32)) - f64::from(x32).log10()).abs();
                worst = worst.max(d);
            }
        }
        assert!(worst < 1e-5, "{worst}");
    }

    fn p() -> AdaptationParams {
        AdaptationParams::default()
    }

    /// Runs a uniform-field step from `from` to `to` cd/m^2 (D65 ratio) in frames of `dt`
    /// seconds; returns (t, log10 l_cones, log10 l_rods) sampled every `every` frames.
    fn run(
        params: &AdaptationParams,
        from: f64,
        to: f64,
        dt: f64,
        minutes: f64,
    ) -> (Thresholds, Vec<(f64, f64, f64)>) {
        let mut s = AdaptationState::adapted_to(params, from, None).unwrap();
        let goal = Thresholds::uniform_field(params, to, None).unwrap();
        let frames = (minutes * 60.0 / dt).round() as usize;
        let mut out = Vec::with_capacity(frames + 1);
        out.push((0.0, s.l_cones.log10(), s.l_rods.log10()));
        for i in 1..=frames {
            s.advance(params, goal, dt);
            out.push((i as f64 * dt, s.l_cones.log10(), s.l_rods.log10()));
        }
        (goal, out)
    }

    fn at(samples: &[(f64, f64, f64)], t: f64) -> (f64, f64) {
        let s = samples
            .iter()
            .min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()))
            .unwrap();
        assert!((s.0 - t).abs() < 1e-6, "no sample at {t}");
        (s.1, s.2)
    }

    #[test]
    fn dark_adaptation_time_course() {
        // 1e4 -> 1e-2 cd/m^2: goals 2.5e-4 cd/m^2 (cones), 6.16e-4 scotopic cd/m^2 (rods);
        // start 250 cd/m^2 and the rod ceiling 0.0625.
        let (g, s) = run(&p(), 1e4, 1e-2, 1.0 / FPS, 50.0);
        let (gc, gr) = (g.cones.log10(), g.rods.log10());
        let dist = |t: f64| {
            let (c, r) = at(&s, t * 60.0);
            ((c - gc).abs(), (r - gr).abs())
        };
        assert!(dist(8.0).0 < 0.1, "cones at 8 min: {}", dist(8.0).0);
        assert!(dist(15.0).1 > 0.5, "rods at 15 min: {}", dist(15.0).1);
        assert!(dist(45.0).1 < 0.1, "rods at 45 min: {}", dist(45.0).1);
        // Hecht's property 1 read the other way: the cones are not done in 3 minutes.
        assert!(dist(3.0).0 > 0.5);
    }

    #[test]
    fn light_adaptation_time_course() {
        let (g, s) = run(&p(), 1e-2, 1e4, 1.0 / FPS, 31.0);
        let (c10, _) = at(&s, 600.0);
        let (_, r30) = at(&s, 1800.0);
        assert!((c10 - g.cones.log10()).abs() < 0.1, "cones at 10 min");
        assert!((r30 - g.rods.log10()).abs() < 0.1, "rods at 30 min");
        // Exact for a fixed rate: distance = 6 decades * exp(-0.0091 * 600) = 0.02543.
        let d = g.cones.log10() - c10;
        assert!((d - 6.0 * (-0.0091f64 * 600.0).exp()).abs() < 1e-6, "{d}");
    }

    #[test]
    fn uniform_field_goal_is_luminance_over_sqrt_rho() {
        let params = p();
        let mut hc = GoalHistogram::new(&params, Class::Cones).unwrap();
        let mut hr = GoalHistogram::new(&params, Class::Rods).unwrap();
        let (c0, c1) = params.clamps(Class::Cones);
        let (r0, r1) = params.clamps(Class::Rods);
        // 0.0137-decade steps so that values fall at every position inside their bins.
        for i in 0..1500 {
            let y = 10f64.powf(-9.0 + 0.0137 * i as f64);
            for (h, lo, hi) in [(&mut hc, c0, c1), (&mut hr, r0, r1)] {
                h.reset();
                for _ in 0..100 {
                    h.add(y as f32);
                }
                let want = (y / 40.0).clamp(lo, hi);
                let got = h.goal();
                // Half a bin (0.005) plus f32 rounding of the value.
                assert!(
                    (got.log10() - want.log10()).abs() <= 0.0051,
                    "y={y}: {got} vs {want}"
                );
            }
        }
        // Thresholds::uniform_field is the exact form.
        let t = Thresholds::uniform_field(&params, 1.0, None).unwrap();
        assert_eq!(t.cones, 1.0 / 40.0);
        assert!((t.rods - 2.465 / 40.0).abs() < 1e-15);
        assert_eq!(
            Thresholds::uniform_field(&params, 1e9, None).unwrap().cones,
            c1
        );
        assert_eq!(
            Thresholds::uniform_field(&params, 1e-9, None).unwrap().rods,
            r0
        );
    }

    #[test]
    fn histogram_two_levels_in_one_window_and_majority() {
        let params = p();
        let mut h = GoalHistogram::new(&params, Class::Cones).unwrap();
        // 1 and 100 cd/m^2 fit together in one window of 3.2 decades: every window position
        // from 100 / 1600 to 1 holds both; the middle of that run is sqrt(0.0625) = 0.25.
        for _ in 0..10 {
            h.add(1.0);
            h.add(100.0);
        }
        assert!(
            (h.goal().log10() - 0.25f64.log10()).abs() < 0.0051,
            "{}",
            h.goal()
        );
        // 1e-2 and 1e3 (5 decades apart) do not: the majority wins.
        h.reset();
        for _ in 0..10 {
            h.add(1e-2);
        }
        for _ in 0..11 {
            h.add(1e3);
        }
        assert!((h.goal().log10() - (1e3f64 / 40.0).log10()).abs() < 0.0051);
        // Zeros, NaN and saturated pixels are left out of the count.
        h.reset();
        h.add(1e3);
        for _ in 0..50 {
            h.add(0.0);
            h.add(f32::NAN);
            h.add(-1.0);
            h.add_saturated();
        }
        assert_eq!((h.counted(), h.zeros(), h.saturated()), (1, 150, 50));
        assert!((h.goal().log10() - (1e3f64 / 40.0).log10()).abs() < 0.0051);
        // Nothing counted: darkness, or the ceiling when saturated pixels dominate.
        h.reset();
        h.add(0.0);
        assert_eq!(h.goal(), params.clamps(Class::Cones).0);
        h.reset();
        h.add_slice_masked(&[5.0, 6.0], &[true, true]).unwrap();
        assert_eq!(h.goal(), params.clamps(Class::Cones).1);
        assert!(h.add_slice_masked(&[5.0], &[true, false]).is_err());
    }

    #[test]
    fn histogram_tie_between_runs_takes_the_longest() {
        let params = p();
        let mut h = GoalHistogram::new(&params, Class::Cones).unwrap();
        // Two equal clusters, 6 decades apart: two tied runs of 320 positions each, so the
        // first (darker) one wins. One more pixel in the bright cluster breaks the tie.
        h.add(1e-2);
        h.add(1e4);
        assert!((h.goal().log10() - (1e-2f64 / 40.0).log10()).abs() < 0.0051);
        h.add(1e4);
        assert!((h.goal().log10() - (1e4f64 / 40.0).log10()).abs() < 0.0051);
        // Tied maxima of different lengths: 1e-3 and 1e-2 (one pixel each) share windows for
        // 220 positions; two pixels at 1e4 fill 320. The longer run wins though it is second.
        h.reset();
        h.add(1e-3);
        h.add(1e-2);
        h.add(1e4);
        h.add(1e4);
        assert!((h.goal().log10() - (1e4f64 / 40.0).log10()).abs() < 0.0051);
    }

    #[test]
    fn halving_the_frame_interval_changes_little() {
        for (from, to) in [(1e4, 1e-2), (1e-2, 1e4), (1e3, 1e-1)] {
            let (_, a) = run(&p(), from, to, 1.0 / 30.0, 10.0);
            let (_, b) = run(&p(), from, to, 1.0 / 60.0, 10.0);
            let (ca, ra) = at(&a, 600.0);
            let (cb, rb) = at(&b, 600.0);
            assert!(
                (ca - cb).abs() < 0.01 && (ra - rb).abs() < 0.01,
                "{from}->{to}"
            );
        }
    }

    #[test]
    fn timelapse_minutes_match_seconds() {
        for (from, to) in [(1e4, 1e-2), (1e-2, 1e4), (1e2, 1e-4)] {
            let (_, sec) = run(&p(), from, to, 1.0, 60.0);
            let (_, min) = run(&p(), from, to, 60.0, 60.0);
            for &(t, c, r) in &min {
                let (c1, r1) = at(&sec, t);
                assert!(
                    (c - c1).abs() < 0.05,
                    "{from}->{to} cones at {t}: {c} vs {c1}"
                );
                assert!(
                    (r - r1).abs() < 0.05,
                    "{from}->{to} rods at {t}: {r} vs {r1}"
                );
            }
        }
    }

    #[test]
    fn eq20_as_printed_fails_the_timelapse() {
        // Why the sub-steps exist: one frozen-rate step per one-minute frame drifts far from
        // the one-second curve at the cone knee (measured: 0.63 decades).
        let literal = AdaptationParams {
            max_substep_log10: f64::INFINITY,
            midpoint_rate: false,
            ..AdaptationParams::default()
        };
        let (_, sec) = run(&literal, 1e4, 1e-2, 1.0, 20.0);
        let (_, min) = run(&literal, 1e4, 1e-2, 60.0, 20.0);
        let worst = min
            .iter()
            .map(|&(t, c, _)| (c - at(&sec, t).0).abs())
            .fold(0.0f64, f64::max);
        assert!(worst > 0.3, "{worst}");
    }

    #[test]
    fn one_long_frame_matches_many_short_ones_at_bounded_cost() {
        // The largest dark jump: cones from their ceiling (62500) to their floor (1e-4), rods
        // from 0.0625 to 1e-6, in one frame of an hour vs 3600 frames of a second.
        let params = p();
        let goal = Thresholds::uniform_field(&params, 1e-9, None).unwrap();
        let start = AdaptationState::adapted_to(&params, 1e9, None).unwrap();
        let mut one = start;
        one.advance(&params, goal, 3600.0);
        let mut many = start;
        for _ in 0..3600 {
            many.advance(&params, goal, 1.0);
        }
        assert!((one.l_cones.log10() - many.l_cones.log10()).abs() < 1e-3);
        assert!((one.l_rods.log10() - many.l_rods.log10()).abs() < 1e-3);
        // 8.8 + 4.8 decades in sub-steps of 0.01 to 0.02 decades.
        assert!(one.report.substeps <= 1400, "{}", one.report.substeps);
    }

    #[test]
    fn rates_known_answers() {
        let params = p();
        // l = 1: a = 1600 / 2 = 800 cd/m^2; cones 0.015203 * 800^-0.13432 = 0.0061942,
        // rods 0.0017289 * 800^-0.20612 = 0.00043590.
        assert!((params.rate(Class::Cones, 1.0, 0.1) - 0.0061942).abs() < 1e-7);
        assert!((params.rate(Class::Rods, 1.0, 0.1) - 0.00043590).abs() < 1e-8);
        assert_eq!(params.rate(Class::Cones, 1.0, 10.0), 0.0091);
        assert_eq!(params.rate(Class::Rods, 1.0, 10.0), 0.0025);
    }

    #[test]
    fn absurd_time_steps_are_clamped_and_counted() {
        let params = p();
        let goal = Thresholds::uniform_field(&params, 1e-2, None).unwrap();
        let start = AdaptationState::adapted_to(&params, 1e4, None).unwrap();
        let mut s = start;
        s.advance(&params, goal, -5.0);
        s.advance(&params, goal, f64::NAN);
        assert_eq!((s.l_cones, s.l_rods), (start.l_cones, start.l_rods));
        assert_eq!((s.report.negative_dt, s.report.non_finite_dt), (1, 1));
        let mut huge = start;
        huge.advance(&params, goal, 1e12);
        huge.advance(&params, goal, f64::INFINITY);
        assert_eq!(huge.report.capped_dt, 2);
        let mut hour = start;
        hour.advance(&params, goal, 3600.0);
        hour.advance(&params, goal, 3600.0);
        assert!((huge.l_cones - hour.l_cones).abs() < 1e-12 * hour.l_cones);
        // Bad goals hold the class and are counted.
        let mut b = start;
        b.advance(
            &params,
            Thresholds {
                cones: f64::NAN,
                rods: -1.0,
            },
            10.0,
        );
        assert_eq!(
            (b.l_cones, b.l_rods, b.report.bad_goals),
            (start.l_cones, start.l_rods, 2)
        );
    }

    #[test]
    fn timestamps_and_time_scale() {
        let params = p();
        let goal = Thresholds::uniform_field(&params, 1e-2, None).unwrap();
        let start = AdaptationState::adapted_to(&params, 1e4, None).unwrap();
        // Timestamps 100, 101, ..., 160 s = 60 one-second steps.
        let mut a = start;
        for i in 0..=60 {
            a.advance_to(&params, goal, 100.0 + i as f64);
        }
        let mut b = start;
        for _ in 0..60 {
            b.advance(&params, goal, 1.0);
        }
        assert!((a.l_cones.log10() - b.l_cones.log10()).abs() < 1e-12);
        // Time scale 60: one real second is a model minute.
        let fast = AdaptationParams {
            time_scale: 60.0,
            ..params
        };
        let mut c = start;
        c.advance(&fast, goal, 1.0);
        let mut d = start;
        d.advance(&params, goal, 60.0);
        assert!((c.l_cones.log10() - d.l_cones.log10()).abs() < 1e-12);
        assert!(c.l_cones < start.l_cones);
    }

    #[test]
    fn constructors_check_and_clamp() {
        let params = p();
        assert!(AdaptationState::adapted_to(&params, 0.0, None).is_err());
        assert!(AdaptationState::adapted_to(&params, f64::NAN, None).is_err());
        assert!(AdaptationState::adapted_to(&params, 1.0, Some(-1.0)).is_err());
        let s = AdaptationState::explicit(&params, 1e-9, 1e9).unwrap();
        assert_eq!(s.l_cones, 1e-4);
        assert_eq!(s.l_rods, 1e2 / 1600.0);
        let s = AdaptationState::adapted_to(&params, 1.0, Some(1.0)).unwrap();
        assert!((s.l_rods - 1.0 / 40.0).abs() < 1e-15);
        assert!((s.adapting_luminance(&params) - 1.0).abs() < 1e-12);
        let bad = AdaptationParams { rho: 1.0, ..params };
        assert!(bad.validate().is_err());
        assert!(GoalHistogram::new(
            &AdaptationParams {
                bin_log10: 1e-4,
                ..params
            },
            Class::Cones
        )
        .is_err());
    }
}
