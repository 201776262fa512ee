//! The spectral scene of the virtual camera and its one-time rendering.
//!
//! The scene is a wall with a ColorChecker (left) and a resolution chart (right: a Siemens star
//! and rows of Sloan letters of decreasing size, black and two lower contrasts), a floor, and per
//! scenario a window on the sky, a candle, lamps. Each point has a reflectance (one of
//! [`N_MATERIALS`] spectra); emitters add radiance with the spectrum of their light.
//!
//! [`render_planes`] integrates the spectra ONCE per light: for every scene pixel (2x2
//! supersampled, so edges are anti-aliased) and every light, the R, G, B, P electron rates the
//! simulated sensor collects when that light's white luminance is 1 cd/m^2. A frame is then a
//! weighted sum of these planes with the lights' luminances at that time: no spectral integral
//! per pixel per frame.

use super::font;
use super::scenario::{Falloff, ScenarioSpec, SKY_BOTTOM};
use mesopic_calibration::spectra::{lmsr_of, photopic_y, product, Curve, SAMPLES};
use mesopic_calibration::{SimulatedSensor, Spectra};
use rayon::prelude::*;

/// Plain wall (a light grey paint).
pub const WALL: usize = 0;
/// Floor.
pub const FLOOR: usize = 1;
/// The ColorChecker's black frame.
pub const CC_FRAME: usize = 2;
/// First ColorChecker patch; patch `i` (0-based, chart order) is `CC_FIRST + i`.
pub const CC_FIRST: usize = 3;
/// The resolution chart's white board.
pub const BOARD: usize = CC_FIRST + 24;
/// Black ink (letters, star).
pub const INK: usize = BOARD + 1;
/// Mid-grey ink (low-contrast letters).
pub const GREY_INK: usize = BOARD + 2;
/// Faint ink (lowest-contrast letters).
pub const FAINT_INK: usize = BOARD + 3;
/// Candle wax.
pub const WAX: usize = BOARD + 4;
/// Window frame / curtain behind the sky band.
pub const WINDOW: usize = BOARD + 5;
/// Number of materials.
pub const N_MATERIALS: usize = WINDOW + 1;

/// Reflectance of each material over 400..=700 nm.
pub fn reflectances() -> Vec<Curve> {
    let s = Spectra::builtin();
    let flat = |r: f64| [r; SAMPLES];
    let mut m = vec![flat(0.0); N_MATERIALS];
    // A light grey wall (Munsell N7-ish).
    m[WALL] = flat(0.35);
    // A darker floor.
    m[FLOOR] = flat(0.12);
    // The chart frame and black ink: a matte black reflects a few percent.
    m[CC_FRAME] = flat(0.04);
    for (i, (_, curve)) in s.colorchecker.iter().enumerate() {
        m[CC_FIRST + i] = *curve;
    }
    // Chart paper.
    m[BOARD] = flat(0.85);
    m[INK] = flat(0.04);
    // Contrast (board - ink) / board of about 50% and 18%.
    m[GREY_INK] = flat(0.42);
    m[FAINT_INK] = flat(0.70);
    // Paraffin wax.
    m[WAX] = flat(0.8);
    m[WINDOW] = flat(0.2);
    m
}

/// Where things are, for a frame of aspect ratio `aspect` (units of H).
#[derive(Debug, Clone, Copy)]
pub struct Layout {
    aspect: f64,
    candle: Option<(f64, f64)>,
    sky: bool,
    cc: (f64, f64, f64),
    board: (f64, f64, f64, f64),
    star: (f64, f64, f64),
}

/// Top and bottom of the two panels (ColorChecker, resolution chart).
const PANEL_TOP: f64 = 0.22;
const PANEL_BOTTOM: f64 = 0.86;
/// The floor starts here.
const FLOOR_TOP: f64 = 0.88;
/// Spokes (black sectors) of the Siemens star.
const STAR_SPOKES: f64 = 18.0;
/// Letter height of the first row, units of H; each next row is this factor smaller.
const LETTER_H0: f64 = 0.07;
const LETTER_STEP: f64 = 0.78;
/// Rows of black letters (the last ones are a few pixels high at 736 rows).
const LETTER_ROWS: usize = 9;
/// Letter height of the three contrast rows under the star.
const CONTRAST_H: f64 = 0.05;

impl Layout {
    /// The layout of `spec` on a frame of aspect ratio `aspect`.
    pub fn new(aspect: f64, spec: &ScenarioSpec) -> Layout {
        let a = aspect;
        // ColorChecker: 6x4 cells in the left panel, square cells.
        let (px0, px1) = (0.03 * a, 0.47 * a);
        let cell = ((px1 - px0) / 6.15).min((PANEL_BOTTOM - PANEL_TOP) / 4.15);
        let cc_x0 = 0.5 * (px0 + px1) - 3.075 * cell;
        let cc_y0 = 0.5 * (PANEL_TOP + PANEL_BOTTOM) - 2.075 * cell;
        let board = (0.52 * a, PANEL_TOP, 0.97 * a, PANEL_BOTTOM);
        let r = (0.22 * (board.2 - board.0)).min(0.28);
        let star = (board.0 + 0.03 + r, board.1 + 0.03 + r, r);
        Layout {
            aspect,
            candle: spec.candle,
            sky: spec.sky,
            cc: (cc_x0, cc_y0, cell),
            board,
            star,
        }
    }

    /// The aspect ratio the layout was made for.
    pub fn aspect(&self) -> f64 {
        self.aspect
    }

    /// The board rectangle (x0, y0, x1, y1).
    pub fn board(&self) -> (f64, f64, f64, f64) {
        self.board
    }

    /// The ColorChecker grid: top-left corner and cell size.
    pub fn colorchecker(&self) -> (f64, f64, f64) {
        self.cc
    }

    /// The Siemens star: centre and radius.
    pub fn star(&self) -> (f64, f64, f64) {
        self.star
    }

    /// Rows of black letters: (top y, letter height, x of the first letter, count) for row `r`.
    pub fn letter_row(&self, r: usize) -> (f64, f64, f64, usize) {
        let (bx0, by0, bx1, _) = self.board;
        let x0 = bx0 + 2.0 * self.star.2 + 0.06;
        let mut y = by0 + 0.03;
        let mut h = LETTER_H0;
        for _ in 0..r {
            y += 1.5 * h;
            h *= LETTER_STEP;
        }
        let n = ((bx1 - 0.02 - x0) / h).floor().max(0.0) as usize;
        (y, h, x0, n)
    }

    /// The contrast rows under the star: (top y, height, x0, count, ink material) for `r` in
    /// 0..3 (black, grey, faint ink).
    pub fn contrast_row(&self, r: usize) -> (f64, f64, f64, usize, usize) {
        let (bx0, _, _, _) = self.board;
        let x0 = bx0 + 0.03;
        let y = self.star.1 + self.star.2 + 0.03 + r as f64 * 1.4 * CONTRAST_H;
        let n = ((2.0 * self.star.2) / CONTRAST_H).floor() as usize;
        let ink = [INK, GREY_INK, FAINT_INK][r.min(2)];
        (y, CONTRAST_H, x0, n, ink)
    }

    /// The letter (index into [`font::LETTERS`]) at position `i` of row `r`: a fixed
    /// scramble, so neighbouring rows differ.
    pub fn letter_at(r: usize, i: usize) -> usize {
        (r * 7 + i * 3 + (i * i) % 5) % font::LETTERS.len()
    }

    fn letters(&self, x: f64, y: f64) -> Option<usize> {
        for r in 0..LETTER_ROWS {
            let (ty, h, x0, n) = self.letter_row(r);
            if y < ty {
                break;
            }
            if y < ty + h && x >= x0 {
                let i = ((x - x0) / h) as usize;
                if i < n {
                    // A cell is 7/7 of h wide: 5 columns of glyph, 2 of space.
                    let u = (x - x0 - i as f64 * h) / (h * 5.0 / 7.0);
                    let v = (y - ty) / h;
                    if font::ink(Self::letter_at(r, i), u, v) {
                        return Some(INK);
                    }
                }
                return None;
            }
        }
        for r in 0..3 {
            let (ty, h, x0, n, ink) = self.contrast_row(r);
            if y >= ty && y < ty + h && x >= x0 {
                let i = ((x - x0) / h) as usize;
                if i < n {
                    let u = (x - x0 - i as f64 * h) / (h * 5.0 / 7.0);
                    if font::ink(Self::letter_at(r + 20, i), u, (y - ty) / h) {
                        return Some(ink);
                    }
                }
            }
        }
        None
    }

    /// The material at scene point (x, y).
    pub fn material_at(&self, x: f64, y: f64) -> usize {
        if self.sky && y < SKY_BOTTOM {
            return WINDOW;
        }
        if let Some((cx, cy)) = self.candle {
            if (x - cx).abs() < 0.012 && y > cy + 0.02 && y < 0.93 {
                return WAX;
            }
        }
        let (cx0, cy0, cell) = self.cc;
        if x >= cx0 && x < cx0 + 6.15 * cell && y >= cy0 && y < cy0 + 4.15 * cell {
            let (u, v) = ((x - cx0) / cell - 0.075, (y - cy0) / cell - 0.075);
            let (i, j) = (u.floor(), v.floor());
            // Patches fill 85% of a cell; the rest is frame.
            if (0.0..6.0).contains(&i)
                && (0.0..4.0).contains(&j)
                && u - i > 0.075
                && u - i < 0.925
                && v - j > 0.075
                && v - j < 0.925
            {
                return CC_FIRST + j as usize * 6 + i as usize;
            }
            return CC_FRAME;
        }
        let (bx0, by0, bx1, by1) = self.board;
        if x >= bx0 && x < bx1 && y >= by0 && y < by1 {
            let (sx, sy, r) = self.star;
            let (dx, dy) = (x - sx, y - sy);
            let d2 = dx * dx + dy * dy;
            if d2 < r * r {
                let sector = ((dy.atan2(dx) + std::f64::consts::PI)
                    / (std::f64::consts::PI / STAR_SPOKES))
                    .floor() as i64;
                return if sector % 2 == 0 { INK } else { BOARD };
            }
            return self.letters(x, y).unwrap_or(BOARD);
        }
        if y >= FLOOR_TOP {
            FLOOR
        } else {
            WALL
        }
    }
}

/// A light's spectrum scaled so that a perfect white diffuser under it has a photopic
/// luminance of 1 cd/m^2, and the scotopic luminance (scotopic cd/m^2) of that white.
pub fn unit_white(spectrum: &Curve) -> (Curve, f64) {
    let y = photopic_y(&lmsr_of(spectrum));
    let s = spectrum.map(|v| v / y);
    (s, lmsr_of(&s)[3])
}

/// The per-light electron-rate planes and what the camera needs to scale them.
#[derive(Debug, Clone)]
pub struct Planes {
    /// Interleaved rates: `data[((y * width + x) * lights + k) * 4 + c]`, e/s at 1 cd/m^2 of
    /// white for light `k`, channel `c` (R, G, B, P), scene pixel (x, y).
    pub data: Vec<f32>,
    /// Scene width (sensor width + 2 margins).
    pub width: usize,
    /// Scene height.
    pub height: usize,
    /// Number of lights.
    pub lights: usize,
    /// `rates[k][m]`: R, G, B, P e/s of material `m` under light `k` (unit white, falloff 1).
    pub rates: Vec<Vec<[f64; 4]>>,
    /// Largest P rate of each light over the scene (emitters included).
    pub peak_p: Vec<f64>,
    /// 5th percentile of each light's P rate: the shadows the longest exposure should lift.
    pub shadow_p: Vec<f64>,
    /// Scotopic over photopic luminance of each light's white.
    pub scotopic_ratio: Vec<f64>,
}

/// Subsamples per pixel side (2x2 anti-aliasing).
const SUPERSAMPLE: usize = 2;

/// Renders every light's plane over a scene of `width x height` pixels whose pixel (x, y) sits
/// at sensor pixel (x - margin, y - margin); `h` is the sensor height (the unit of length).
pub fn render_planes(
    spec: &ScenarioSpec,
    layout: &Layout,
    sensor: &SimulatedSensor,
    width: usize,
    height: usize,
    margin: usize,
    h: usize,
) -> Planes {
    let refl = reflectances();
    let nl = spec.lights.len();
    let mut units = Vec::with_capacity(nl);
    let mut scotopic_ratio = Vec::with_capacity(nl);
    for l in &spec.lights {
        let (s, r) = unit_white(&l.illuminant.spectrum());
        units.push(s);
        scotopic_ratio.push(r);
    }
    let rates: Vec<Vec<[f64; 4]>> = units
        .iter()
        .map(|s| {
            refl.iter()
                .map(|m| sensor.electron_rates(&product(m, s)))
                .collect()
        })
        .collect();
    let emit: Vec<[f64; 4]> = units.iter().map(|s| sensor.electron_rates(s)).collect();
    let falloffs: Vec<Falloff> = spec.lights.iter().map(|l| l.falloff).collect();
    let hf = h as f64;
    let mut data = vec![0f32; width * height * nl * 4];
    let row_len = width * nl * 4;
    let inv = 1.0 / (SUPERSAMPLE * SUPERSAMPLE) as f64;
    data.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(py, row)| {
            let mut acc = vec![[0f64; 4]; nl];
            for px in 0..width {
                acc.iter_mut().for_each(|a| *a = [0.0; 4]);
                for sy in 0..SUPERSAMPLE {
                    for sx in 0..SUPERSAMPLE {
                        let x = (px as f64 - margin as f64
                            + (sx as f64 + 0.5) / SUPERSAMPLE as f64)
                            / hf;
                        let y = (py as f64 - margin as f64
                            + (sy as f64 + 0.5) / SUPERSAMPLE as f64)
                            / hf;
                        let m = layout.material_at(x, y);
                        for k in 0..nl {
                            let g = falloffs[k].at(x, y);
                            for c in 0..4 {
                                acc[k][c] += g * rates[k][m][c];
                            }
                        }
                        for e in &spec.emitters {
                            if e.shape.contains(x, y) {
                                for c in 0..4 {
                                    acc[e.light][c] += e.relative_luminance * emit[e.light][c];
                                }
                            }
                        }
                    }
                }
                for k in 0..nl {
                    for c in 0..4 {
                        row[(px * nl + k) * 4 + c] = (acc[k][c] * inv) as f32;
                    }
                }
            }
        });
    // Exposure statistics of each light's P plane (every 3rd pixel is plenty).
    let mut peak_p = vec![0.0; nl];
    let mut shadow_p = vec![0.0; nl];
    for k in 0..nl {
        let mut p: Vec<f32> = data
            .chunks_exact(nl * 4)
            .step_by(3)
            .map(|px| px[k * 4 + 3])
            .collect();
        p.sort_by(f32::total_cmp);
        peak_p[k] = f64::from(*p.last().unwrap_or(&0.0));
        shadow_p[k] = f64::from(p[p.len() / 20]);
    }
    Planes {
        data,
        width,
        height,
        lights: nl,
        rates,
        peak_p,
        shadow_p,
        scotopic_ratio,
    }
}

#[cfg(test)]
mod tests {
    use super::super::scenario::{Illuminant, Scenario};
    use super::*;

    fn chart(aspect: f64) -> (ScenarioSpec, Layout) {
        let spec = Scenario::Chart {
            luminance_cd_m2: 1.0,
            illuminant: Illuminant::D65,
        }
        .build(aspect);
        let l = Layout::new(aspect, &spec);
        (spec, l)
    }

    #[test]
    fn unit_white_has_one_candela_and_the_known_sp_ratio() {
        let (s, r) = unit_white(&Spectra::builtin().d65);
        assert!((photopic_y(&lmsr_of(&s)) - 1.0).abs() < 1e-12);
        // cli.md's D65 ratio is 2.465 (full-range CIE tables); truncated to 400-700 nm with
        // the built-in cone-based tables it comes out near 2.33.
        assert!((2.2..2.6).contains(&r), "{r}");
        // A 1900 K candle is far redder: fewer scotopic per photopic candela.
        let (_, candle) = unit_white(&mesopic_calibration::planck_radiance(1900.0).unwrap());
        assert!(candle < 0.6 * r, "{candle}");
    }

    #[test]
    fn layout_places_patches_letters_and_star_where_documented() {
        let (_, l) = chart(1320.0 / 736.0);
        let (x0, y0, cell) = l.colorchecker();
        // Centre of cell (i, j) is patch j*6+i.
        for j in 0..4 {
            for i in 0..6 {
                let x = x0 + (i as f64 + 0.575) * cell;
                let y = y0 + (j as f64 + 0.575) * cell;
                assert_eq!(l.material_at(x, y), CC_FIRST + j * 6 + i);
            }
        }
        // Between patches: the black frame.
        assert_eq!(l.material_at(x0 + 1.075 * cell, y0 + 0.5 * cell), CC_FRAME);
        // The star alternates ink and board around its centre.
        let (sx, sy, r) = l.star();
        let ring: Vec<usize> = (0..720)
            .map(|i| {
                let a = (i as f64 + 0.3) / 720.0 * std::f64::consts::TAU;
                l.material_at(sx + 0.8 * r * a.cos(), sy + 0.8 * r * a.sin())
            })
            .collect();
        assert!(ring.iter().all(|&m| m == INK || m == BOARD));
        let flips = (0..720).filter(|&i| ring[i] != ring[(i + 1) % 720]).count();
        assert_eq!(flips, 2 * STAR_SPOKES as usize);
        // The first letter row: its letters have ink, and the gap between letters has none.
        let (ty, h, lx0, n) = l.letter_row(0);
        assert!(n >= 4);
        let g = Layout::letter_at(0, 0);
        let mut ink = 0;
        for row in 0..7 {
            for col in 0..5 {
                let x = lx0 + (col as f64 + 0.5) / 5.0 * h * 5.0 / 7.0;
                let y = ty + (row as f64 + 0.5) / 7.0 * h;
                let want = font::GLYPHS[g][row] & (0b10000 >> col) != 0;
                assert_eq!(l.material_at(x, y) == INK, want, "row {row} col {col}");
                ink += usize::from(want);
            }
        }
        assert!(ink > 10);
        assert_eq!(l.material_at(lx0 + 0.9 * h, ty + 0.5 * h), BOARD);
        // Rows shrink and stay on the board.
        let (_, _, _, by1) = l.board();
        let (ty8, h8, _, n8) = l.letter_row(LETTER_ROWS - 1);
        assert!(ty8 + h8 < by1 && n8 > n && h8 < 0.2 * h);
        // The contrast rows sit under the star, on the board.
        let (cy, ch, _, cn, ink) = l.contrast_row(2);
        assert!(cy > sy + r && cy + ch < by1 && cn >= 5 && ink == FAINT_INK);
    }

    #[test]
    fn planes_give_the_sensor_rates_of_each_material() {
        // A tiny frame (H = 40 px): the wall pixel's P rate must equal the sensor's rate for
        // the wall's reflectance under unit-white D65, and doubling nothing changes it.
        let (spec, l) = chart(2.0);
        let sensor = SimulatedSensor::default();
        let p = render_planes(&spec, &l, &sensor, 80, 40, 0, 40);
        assert_eq!(p.lights, 1);
        let (d65, _) = unit_white(&Spectra::builtin().d65);
        let want = sensor.electron_rates(&product(&[0.35; SAMPLES], &d65));
        // Pixel (1, 1) is wall (top-left corner).
        let px = &p.data[(40 + 1) * 4..(40 + 1) * 4 + 4];
        for c in 0..4 {
            assert!(
                (f64::from(px[c]) / want[c] - 1.0).abs() < 1e-5,
                "channel {c}: {} vs {}",
                px[c],
                want[c]
            );
        }
        // The brightest P in a chart scene is the board (0.85) or the CC white (~0.9).
        let board = sensor.electron_rates(&product(&[0.85; SAMPLES], &d65))[3];
        assert!(p.peak_p[0] >= 0.99 * board && p.peak_p[0] < 1.1 * board);
        assert!(p.shadow_p[0] < p.peak_p[0]);
    }
}
