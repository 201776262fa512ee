//! The auto-bracket controller: pure logic, no I/O. From the statistics of the frames just
//! captured it keeps the bracket's shortest exposure short enough that the highlights stay
//! below saturation and its longest exposure long enough that the shadows stay above the noise
//! floor, with between them a geometric ladder of exposures (at most
//! [`AutoBracketConfig::stops_between`] stops apart).
//!
//! The two ends are filtered like libcamera's AGC filter: each end moves in the log domain by a
//! fraction ([`AutoBracketConfig::speed`]) of its error per observed frame, at most
//! [`AutoBracketConfig::max_step_stops`] per frame, and with hysteresis: an end at rest only
//! starts to move when its error exceeds [`AutoBracketConfig::start_stops`], and once moving it
//! stops when the error falls under [`AutoBracketConfig::settle_stops`]. The schedule handed out
//! is snapped to a 1/3-stop ladder so that small drifts do not reprogram the camera.
//!
//! Use: measure each frame with [`FrameStatistics::measure`] (a histogram made once), pass the
//! result and the frame's bracket position to [`AutoBracket::observe`], and at the end of a
//! bracket cycle program the source with [`AutoBracket::schedule`] when it differs from the one
//! running. Exposure here means exposure time times analogue gain; gain is used only above the
//! longest exposure time the source allows.

use crate::source::{BracketEntry, BracketSchedule, MAX_BRACKET};

/// Settings of the controller. [`AutoBracketConfig::new`] gives the defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutoBracketConfig {
    /// Shortest exposure time the source allows, s.
    pub min_exposure_s: f64,
    /// Longest exposure time the source allows (e.g. 90% of the frame interval), s.
    pub max_exposure_s: f64,
    /// Largest analogue gain used above the longest exposure time.
    pub max_gain: f64,
    /// Quantile of the shortest frame that must stay below saturation (the brightest
    /// `1 - highlight_quantile` of the photosites, lamps and speculars, may clip).
    pub highlight_quantile: f64,
    /// Where that quantile is put, as a fraction of the range from black to white.
    pub highlight_target: f64,
    /// A quantile at or above this fraction of the range counts as saturated.
    pub saturation: f64,
    /// Quantile of the longest frame that must stay above the noise floor.
    pub shadow_quantile: f64,
    /// Where that quantile is put, as a fraction of the range from black to white.
    pub shadow_target: f64,
    /// Largest change of either end per observed frame, stops.
    pub max_step_stops: f64,
    /// Fraction of an end's error (in stops) corrected per observed frame.
    pub speed: f64,
    /// An end at rest starts moving when its error exceeds this, stops.
    pub start_stops: f64,
    /// A moving end comes to rest when its error falls below this, stops.
    pub settle_stops: f64,
    /// Largest ratio between neighbouring exposures of the bracket, stops.
    pub stops_between: f64,
    /// Most exposures in the bracket (1 to [`MAX_BRACKET`]).
    pub max_exposures: usize,
}

impl AutoBracketConfig {
    /// The defaults for a source with these exposure limits.
    pub fn new(min_exposure_s: f64, max_exposure_s: f64) -> AutoBracketConfig {
        AutoBracketConfig {
            min_exposure_s,
            max_exposure_s,
            // 16x (4 stops): beyond that a long exposure's read noise is no longer the limit.
            max_gain: 16.0,
            // The brightest 0.2% may clip: lamps and speculars are a few hundred photosites
            // of a megapixel frame, and chasing them would starve everything else.
            highlight_quantile: 0.998,
            // 70% of the range: room for the scene to brighten by half a stop between
            // frames before the quantile clips.
            highlight_target: 0.7,
            // 98% of the range: the knee of a real sensor's response starts about here.
            saturation: 0.98,
            // The darkest 5% may stay in the noise (deep shadows, black clothes).
            shadow_quantile: 0.05,
            // 2% of the range, about 80 DN of a 12-bit sensor or 400 e- of a 20 ke- well: a
            // shot-noise SNR of 20 above a read noise of a few DN.
            shadow_target: 0.02,
            // 2 stops per frame: a 1000x (10 stop) change is followed in 5 frames of an end.
            max_step_stops: 2.0,
            // 0.8 of the error per frame: converges in a few frames, and a gain below 1 with
            // no overshoot cannot oscillate on a static scene.
            speed: 0.8,
            // Half a stop: noise in a quantile and flicker stay under it, so a static scene
            // never reprograms the camera.
            start_stops: 0.5,
            // 1/6 stop: half a snap step of the 1/3-stop ladder.
            settle_stops: 1.0 / 6.0,
            // 3 stops (8x): the HDR merge's hat weights still overlap well at 8x.
            stops_between: 3.0,
            // 4 exposures of 3 stops span 9 stops plus the sensor's own 12.
            max_exposures: 4,
        }
    }

    /// Checks every field; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let frac = |v: f64| v.is_finite() && v > 0.0 && v < 1.0;
        if !pos(self.min_exposure_s) || !pos(self.max_exposure_s) {
            return Err(format!(
                "exposure limits {} s .. {} s: expected positive seconds",
                self.min_exposure_s, self.max_exposure_s
            ));
        }
        if self.min_exposure_s > self.max_exposure_s {
            return Err(format!(
                "shortest exposure {} s is longer than the longest {} s",
                self.min_exposure_s, self.max_exposure_s
            ));
        }
        if !(self.max_gain.is_finite() && self.max_gain >= 1.0) {
            return Err(format!("max_gain {}: expected at least 1", self.max_gain));
        }
        for (name, v) in [
            ("highlight_quantile", self.highlight_quantile),
            ("highlight_target", self.highlight_target),
            ("saturation", self.saturation),
            ("shadow_quantile", self.shadow_quantile),
            ("shadow_target", self.shadow_target),
        ] {
            if !frac(v) {
                return Err(format!("{name} {v}: expected a fraction between 0 and 1"));
            }
        }
        if self.highlight_target >= self.saturation || self.shadow_target >= self.highlight_target {
            return Err(format!(
                "targets: expected shadow_target {} < highlight_target {} < saturation {}",
                self.shadow_target, self.highlight_target, self.saturation
            ));
        }
        if !(self.speed.is_finite() && self.speed > 0.0 && self.speed <= 1.0) {
            return Err(format!(
                "speed {}: expected more than 0, at most 1",
                self.speed
            ));
        }
        if !pos(self.max_step_stops) || !pos(self.stops_between) {
            return Err("max_step_stops and stops_between: expected positive stops".into());
        }
        if !(self.settle_stops.is_finite()
            && self.settle_stops >= 0.0
            && self.settle_stops <= self.start_stops)
        {
            return Err(format!(
                "hysteresis: expected 0 <= settle_stops {} <= start_stops {}",
                self.settle_stops, self.start_stops
            ));
        }
        if !(1..=MAX_BRACKET).contains(&self.max_exposures) {
            return Err(format!(
                "max_exposures {}: expected 1 to {MAX_BRACKET}",
                self.max_exposures
            ));
        }
        Ok(())
    }

    /// Longest effective exposure (time times gain).
    fn max_effective(&self) -> f64 {
        self.max_exposure_s * self.max_gain
    }
}

/// What the controller needs to know about one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameStats {
    /// Exposure time of the frame, s.
    pub exposure_s: f64,
    /// Analogue gain of the frame.
    pub gain: f64,
    /// The highlight quantile, DN above black.
    pub highlight_dn: f64,
    /// The median, DN above black: when the highlights clip, the median times the spread
    /// last seen between the two tells how far over they are.
    pub median_dn: f64,
    /// The shadow quantile, DN above black.
    pub shadow_dn: f64,
    /// White minus black level, DN.
    pub range_dn: f64,
}

/// Histogram-based frame measurement, its buffer made once.
#[derive(Debug, Clone)]
pub struct FrameStatistics {
    bins: Vec<u32>,
    highlight_quantile: f64,
    shadow_quantile: f64,
}

/// Rows skipped between measured rows: every 3rd row (3 is coprime with the 4-row CFA tile, so
/// every tile row is measured) cuts the cost to a third and the quantiles barely move.
const ROW_STEP: usize = 3;

impl FrameStatistics {
    /// A histogram of `white_level + 1` bins, for frames up to that level.
    pub fn new(white_level: u16, config: &AutoBracketConfig) -> FrameStatistics {
        FrameStatistics {
            bins: vec![0; usize::from(white_level) + 1],
            highlight_quantile: config.highlight_quantile,
            shadow_quantile: config.shadow_quantile,
        }
    }

    /// Measures a row-major mosaic (`width` samples per row). Samples above the histogram's
    /// white level count as white. Allocates nothing.
    #[allow(clippy::too_many_arguments)]
    pub fn measure(
        &mut self,
        data: &[u16],
        width: usize,
        black_level: u16,
        white_level: u16,
        exposure_s: f64,
        gain: f64,
    ) -> FrameStats {
        self.bins.iter_mut().for_each(|b| *b = 0);
        let top = self.bins.len() - 1;
        let mut n = 0u64;
        if width > 0 {
            for row in data.chunks_exact(width).step_by(ROW_STEP) {
                for &v in row {
                    self.bins[usize::from(v).min(top)] += 1;
                }
                n += width as u64;
            }
        }
        let black = f64::from(black_level);
        let quantile = |bins: &[u32], q: f64| -> f64 {
            if n == 0 {
                return 0.0;
            }
            let want = (q * n as f64).ceil().max(1.0) as u64;
            let mut acc = 0u64;
            for (v, &c) in bins.iter().enumerate() {
                acc += u64::from(c);
                if acc >= want {
                    return v as f64;
                }
            }
            top as f64
        };
        let hi = quantile(&self.bins, self.highlight_quantile);
        let lo = quantile(&self.bins, self.shadow_quantile);
        let mid = quantile(&self.bins, 0.5);
        FrameStats {
            exposure_s,
            gain,
            highlight_dn: (hi - black).max(0.0),
            median_dn: (mid - black).max(0.0),
            shadow_dn: (lo - black).max(0.0),
            range_dn: (f64::from(white_level) - black).max(1.0),
        }
    }
}

/// One end of the bracket: its effective exposure and whether it is moving (hysteresis).
#[derive(Debug, Clone, Copy, PartialEq)]
struct End {
    value: f64,
    moving: bool,
    /// Sign of the last step of the current move (0 at rest).
    direction: f64,
}

impl End {
    /// Moves toward `desired` by the filter's rule; returns the step taken, in stops.
    fn follow(&mut self, desired: f64, c: &AutoBracketConfig, lo: f64, hi: f64) -> f64 {
        let err = (desired / self.value).log2();
        if !err.is_finite() {
            return 0.0;
        }
        // Turning back is starting a new move: it must clear the start threshold too, so a
        // small overshoot is held rather than corrected back and forth.
        if self.moving && self.direction * err < 0.0 && err.abs() <= c.start_stops {
            self.moving = false;
        }
        if !self.moving && err.abs() > c.start_stops {
            self.moving = true;
        }
        if !self.moving {
            self.direction = 0.0;
            return 0.0;
        }
        self.direction = err.signum();
        let step = (c.speed * err).clamp(-c.max_step_stops, c.max_step_stops);
        let before = self.value;
        self.value = (self.value * step.exp2()).clamp(lo, hi);
        // At rest once close enough, or pinned at a limit it cannot pass.
        let after_err = (desired / self.value).log2();
        if after_err.abs() < c.settle_stops || self.value == before {
            self.moving = false;
            self.direction = 0.0;
        }
        (self.value / before).log2()
    }
}

/// The controller. See the module docs.
#[derive(Debug, Clone)]
pub struct AutoBracket {
    config: AutoBracketConfig,
    short: End,
    long: End,
    schedule: BracketSchedule,
    last_short_step: f64,
    last_long_step: f64,
    /// Highlight quantile over median of the last unclipped short frame (None until seen).
    spread: Option<f64>,
}

impl AutoBracket {
    /// A controller starting from a single exposure of `start_s` (clamped to the limits).
    pub fn new(config: AutoBracketConfig, start_s: f64) -> Result<AutoBracket, String> {
        config.validate()?;
        let start = if start_s.is_finite() && start_s > 0.0 {
            start_s
        } else {
            config.min_exposure_s
        }
        .clamp(config.min_exposure_s, config.max_effective());
        let end = End {
            value: start,
            moving: false,
            direction: 0.0,
        };
        let mut c = AutoBracket {
            config,
            short: end,
            long: end,
            schedule: BracketSchedule::single(config.min_exposure_s, 1.0)
                .map_err(|e| e.to_string())?,
            last_short_step: 0.0,
            last_long_step: 0.0,
            spread: None,
        };
        c.schedule = c.build();
        Ok(c)
    }

    /// The settings.
    pub fn config(&self) -> &AutoBracketConfig {
        &self.config
    }

    /// The bracket the controller wants now (ascending exposures).
    pub fn schedule(&self) -> &BracketSchedule {
        &self.schedule
    }

    /// The effective exposure (time x gain) of the shortest and the longest end, s.
    pub fn ends(&self) -> (f64, f64) {
        (self.short.value, self.long.value)
    }

    /// True while either end is still moving toward its target.
    pub fn is_settling(&self) -> bool {
        self.short.moving || self.long.moving
    }

    /// The steps (stops) the last observation made to the short and the long end.
    pub fn last_steps(&self) -> (f64, f64) {
        (self.last_short_step, self.last_long_step)
    }

    /// Takes one frame's statistics. `bracket_index` and `bracket_count` are the frame's
    /// position in the bracket that made it (ascending, as this controller's schedules are):
    /// index 0 steers the short end, the last index the long end (a single exposure both).
    /// Returns true when [`AutoBracket::schedule`] changed.
    pub fn observe(&mut self, s: &FrameStats, bracket_index: u8, bracket_count: u8) -> bool {
        let c = self.config;
        let e = s.exposure_s * s.gain;
        self.last_short_step = 0.0;
        self.last_long_step = 0.0;
        if !(e.is_finite() && e > 0.0 && s.range_dn > 0.0) {
            return false;
        }
        let max_step = c.max_step_stops.exp2();
        let (lo, hi) = (c.min_exposure_s, c.max_effective());
        if bracket_index == 0 {
            let target = c.highlight_target * s.range_dn;
            let sat = c.saturation * s.range_dn;
            let desired = if s.highlight_dn < sat {
                if s.median_dn >= 1.0 {
                    self.spread = Some(s.highlight_dn / s.median_dn);
                }
                e * target / s.highlight_dn.max(1.0)
            } else {
                match self.spread {
                    // Clipped but the median is not: the scene's spread from median to
                    // highlights, as last seen, says how far over the highlights are.
                    Some(k) if s.median_dn >= 1.0 && s.median_dn < sat => {
                        e * target / (k * s.median_dn).max(sat)
                    }
                    // How far over is unknown: step down as far as allowed.
                    _ => e / max_step,
                }
            };
            self.last_short_step = self.short.follow(desired, &c, lo, hi);
        }
        if bracket_index + 1 >= bracket_count.max(1) {
            let target = c.shadow_target * s.range_dn;
            let desired = if s.shadow_dn >= c.saturation * s.range_dn {
                e / max_step
            } else if s.shadow_dn < 1.0 {
                // At black: below one DN the signal is lost in the noise; open up fully.
                e * max_step
            } else {
                e * target / s.shadow_dn
            };
            let floor = self.short.value;
            self.last_long_step = self.long.follow(desired, &c, floor, hi);
        }
        if self.long.value < self.short.value {
            self.long.value = self.short.value;
        }
        let next = self.build();
        if next != self.schedule {
            self.schedule = next;
            true
        } else {
            false
        }
    }

    /// The bracket from the two ends: a geometric ladder at most `stops_between` apart, each
    /// exposure snapped to the 1/3-stop ladder `2^(k/3)` s and split into time and gain.
    fn build(&self) -> BracketSchedule {
        let c = &self.config;
        let (short, long) = (self.short.value, self.long.value.max(self.short.value));
        let span = (long / short).log2();
        let n = if span < c.stops_between / 2.0 {
            1
        } else {
            (1 + (span / c.stops_between).ceil() as usize).min(c.max_exposures)
        };
        let mut entries = [BracketEntry {
            exposure_s: c.min_exposure_s,
            gain: 1.0,
        }; MAX_BRACKET];
        let mut k_prev = i64::MIN;
        let mut m = 0;
        for i in 0..n {
            let f = if n == 1 {
                0.0
            } else {
                i as f64 / (n - 1) as f64
            };
            let eff = short * (long / short).powf(f);
            // Third-stop index; distinct entries only (rounding can merge two).
            let k = (3.0 * eff.log2()).round() as i64;
            if k <= k_prev {
                continue;
            }
            k_prev = k;
            let eff = (k as f64 / 3.0).exp2();
            let time = eff.clamp(c.min_exposure_s, c.max_exposure_s);
            let gain = (eff / time).clamp(1.0, c.max_gain);
            entries[m] = BracketEntry {
                exposure_s: time,
                gain,
            };
            m += 1;
        }
        // Two snapped entries can still clamp to the same time and gain at a limit.
        let mut out = [entries[0]; MAX_BRACKET];
        let mut len = 0;
        for e in &entries[..m] {
            if len == 0 || out[len - 1] != *e {
                out[len] = *e;
                len += 1;
            }
        }
        BracketSchedule::new(&out[..len.max(1)]).expect("entries are positive and finite")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The virtual camera's 12-bit levels: the range the controller works in.
    const WHITE: u16 = 4095;
    const BLACK: u16 = 64;

    /// A synthetic sensor: photosites with reflectances spread log-uniformly over 1000:1, a
    /// linear response of `K` DN per (cd/m^2 x s), clipped at white, plus a fixed pattern of
    /// +-2 DN (a stand-in for noise that is the same in every run).
    struct Scene {
        refl: Vec<f64>,
    }

    /// DN per unit of luminance x exposure: a white of 100 cd/m^2 fills the range at 10 ms.
    const K: f64 = 4031.0 / (100.0 * 0.01);

    impl Scene {
        fn new(n: usize) -> Scene {
            // 1000:1 from the darkest to the brightest surface, 99.9% of them.
            let refl = (0..n)
                .map(|i| 10f64.powf(-3.0 * ((i * 7919) % n) as f64 / n as f64))
                .collect();
            Scene { refl }
        }

        fn frame(&self, lum: f64, e: &BracketEntry, out: &mut [u16]) {
            for (i, (o, r)) in out.iter_mut().zip(&self.refl).enumerate() {
                let dn =
                    f64::from(BLACK) + K * r * lum * e.exposure_s * e.gain + ((i % 5) as f64 - 2.0);
                *o = dn.round().clamp(0.0, f64::from(WHITE)) as u16;
            }
        }
    }

    fn config() -> AutoBracketConfig {
        // A 30 fps camera: 30 ms longest exposure, 10 us shortest.
        AutoBracketConfig::new(10e-6, 0.03)
    }

    /// One simulated frame: scene time, the short and long end after it, and its statistics
    /// if it was the bracket's shortest / longest frame.
    type Row = (f64, f64, f64, Option<FrameStats>, Option<FrameStats>);

    /// Runs the camera loop: the bracket cycles one entry per frame; the controller sees every
    /// frame and the camera is reprogrammed at the end of each cycle. Returns, per frame, the
    /// scene time, the short and long effective exposures and the short/long statistics.
    fn simulate(lum: impl Fn(f64) -> f64, seconds: f64, fps: f64) -> Vec<Row> {
        let (w, h) = (60, 60);
        let scene = Scene::new(w * h);
        let mut buf = vec![0u16; w * h];
        let c = config();
        let mut ctl = AutoBracket::new(c, 1e-3).unwrap();
        let mut stats = FrameStatistics::new(WHITE, &c);
        let mut running = *ctl.schedule();
        let mut pos = 0;
        let mut out = Vec::new();
        for f in 0..(seconds * fps) as usize {
            let t = f as f64 / fps;
            let e = running.entries()[pos];
            scene.frame(lum(t), &e, &mut buf);
            let s = stats.measure(&buf, w, BLACK, WHITE, e.exposure_s, e.gain);
            let n = running.len() as u8;
            ctl.observe(&s, pos as u8, n);
            let short = (pos == 0).then_some(s);
            let long = (pos + 1 == running.len()).then_some(s);
            let (a, b) = ctl.ends();
            out.push((t, a, b, short, long));
            pos += 1;
            if pos == running.len() {
                pos = 0;
                running = *ctl.schedule();
            }
        }
        out
    }

    /// Sign changes of the nonzero steps of a series.
    fn sign_changes(v: impl Iterator<Item = f64>) -> usize {
        let v: Vec<f64> = v.collect();
        let steps: Vec<f64> = v
            .windows(2)
            .map(|w| (w[1] / w[0]).log2())
            .filter(|s| s.abs() > 1e-9)
            .collect();
        steps.windows(2).filter(|w| w[0] * w[1] < 0.0).count()
    }

    #[test]
    fn a_1000x_brightening_in_one_second_is_rebracketed_within_a_second_without_oscillation() {
        // 2 s at 10 cd/m^2 (settle), then 1 s of exponential brightening to 1e4 cd/m^2, then
        // 2 s steady.
        let lum = |t: f64| {
            if t < 2.0 {
                10.0
            } else if t < 3.0 {
                10.0 * 1000f64.powf(t - 2.0)
            } else {
                1e4
            }
        };
        let run = simulate(lum, 5.0, 30.0);
        let c = config();
        let range = f64::from(WHITE - BLACK);
        // Before the change: settled, highlights unclipped, shadows above the floor.
        let before: Vec<_> = run.iter().filter(|r| r.0 > 1.5 && r.0 < 2.0).collect();
        assert!(before
            .iter()
            .filter_map(|r| r.3)
            .all(|s| s.highlight_dn < c.saturation * range));
        // From 1 s after the brightening ended (t >= 4): every short frame's highlights below
        // saturation and every long frame's shadows above half the floor target.
        for r in run.iter().filter(|r| r.0 >= 4.0) {
            if let Some(s) = r.3 {
                assert!(
                    s.highlight_dn < c.saturation * range,
                    "t = {:.2}: highlights {} DN clip",
                    r.0,
                    s.highlight_dn
                );
                assert!(s.highlight_dn > 0.3 * range, "t = {:.2}: too dark", r.0);
            }
            if let Some(s) = r.4 {
                assert!(
                    s.shadow_dn > 0.5 * c.shadow_target * range,
                    "t = {:.2}: shadows {} DN in the noise",
                    r.0,
                    s.shadow_dn
                );
            }
        }
        // From the onset of the change on: the short end only ever steps down (no sign change).
        let after = run.iter().filter(|r| r.0 >= 2.0);
        assert_eq!(sign_changes(after.clone().map(|r| r.1)), 0, "short end");
        assert!(sign_changes(after.map(|r| r.2)) <= 1, "long end");
        // The ends moved by about the 1000x of the scene (10 stops, within a stop).
        let (s0, s1) = (before.last().unwrap().1, run.last().unwrap().1);
        let stops = (s0 / s1).log2();
        assert!((stops - 1000f64.log2()).abs() < 1.0, "{stops} stops");
    }

    #[test]
    fn a_static_scene_never_reprograms_the_camera_once_settled() {
        let run = simulate(|_| 50.0, 4.0, 30.0);
        let settled: Vec<_> = run.iter().filter(|r| r.0 >= 1.0).collect();
        let first = (settled[0].1, settled[0].2);
        for r in &settled {
            assert_eq!((r.1, r.2), first, "t = {:.2}", r.0);
        }
    }

    #[test]
    fn a_dark_scene_opens_up_to_the_limit_and_uses_gain() {
        // 0.001 cd/m^2: even 30 ms x 16 is not enough for the shadows; the long end pins at
        // the limit instead of hunting.
        let run = simulate(|_| 0.001, 3.0, 30.0);
        let c = config();
        let last = run.last().unwrap();
        assert!(
            (last.2 - c.max_exposure_s * c.max_gain).abs() < 1e-12,
            "{}",
            last.2
        );
        assert_eq!(sign_changes(run.iter().map(|r| r.2)), 0);
    }

    #[test]
    fn schedules_are_ascending_distinct_and_within_limits() {
        let c = config();
        let mut ctl = AutoBracket::new(c, 1e-3).unwrap();
        ctl.short.value = 20e-6;
        ctl.long.value = 0.4;
        let s = ctl.build();
        assert_eq!(s.len(), 4, "{s:?}");
        let eff: Vec<f64> = s.entries().iter().map(|e| e.exposure_s * e.gain).collect();
        assert!(eff.windows(2).all(|w| w[1] > w[0]), "{eff:?}");
        for e in s.entries() {
            assert!(e.exposure_s >= c.min_exposure_s && e.exposure_s <= c.max_exposure_s);
            assert!(e.gain >= 1.0 && e.gain <= c.max_gain);
        }
        // 0.4 s effective is above 30 ms: the last entry is 30 ms with gain.
        assert_eq!(s.entries()[3].exposure_s, 0.03);
        assert!(s.entries()[3].gain > 8.0);
        // Close ends: a single exposure.
        ctl.long.value = 25e-6;
        assert_eq!(ctl.build().len(), 1);
    }

    #[test]
    fn quantiles_known_answers_and_bad_configs() {
        let c = config();
        let mut st = FrameStatistics::new(WHITE, &c);
        // 3 rows of 1000: only row 0 is measured (ROW_STEP = 3); values black + 0..999.
        let mut d = vec![0u16; 3000];
        for (i, v) in d.iter_mut().enumerate() {
            *v = if i < 1000 { BLACK + i as u16 } else { WHITE };
        }
        let s = st.measure(&d, 1000, BLACK, WHITE, 0.01, 2.0);
        // 5% of 1000 = the 50th smallest = 49 above black; 99.8% = the 998th = 997.
        assert_eq!(s.shadow_dn, 49.0);
        assert_eq!(s.highlight_dn, 997.0);
        assert_eq!(s.range_dn, f64::from(WHITE - BLACK));
        let mut bad = c;
        bad.max_exposures = 0;
        assert!(bad.validate().unwrap_err().contains("max_exposures"));
        let mut bad = c;
        bad.min_exposure_s = 1.0;
        assert!(AutoBracket::new(bad, 1e-3).is_err());
        let mut bad = c;
        bad.settle_stops = 1.0;
        assert!(bad.validate().unwrap_err().contains("hysteresis"));
    }
}
