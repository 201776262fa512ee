//! Known full-resolution RGBP scenes and the measurements the demosaic quality tests make on
//! them.
//!
//! - Scenes: [`smooth_scene`] (gradients and low-frequency colour blobs) and
//!   [`resolution_chart`] (a printed chart's proportions: mostly paper, with compact groups of
//!   fine lines 1-4 px wide in three orientations, block letters, a Siemens star, slanted
//!   edges, saturated colour patches on grey and colour-on-colour edges). Both are drawn
//!   as reflectances `(r, g, b)` in `[0, 1]` and turned into sensor DN above black by
//!   [`rgbp_of`], one plausible RGBP relation for every surface: `P = P_GAIN * (R + G + B)`,
//!   a panchromatic channel that sees all colours.
//! - Sensor: [`mosaic`] samples a truth through a [`CfaTile`] and adds the black level;
//!   [`salt_and_pepper`] sets a seeded random fraction of photosites to 0 or white.
//! - Measures: [`psnr`] over all four planes, [`error_by_element`] (each chart element's share
//!   of the squared error, by the boxes of [`CHART_ELEMENTS`]), [`edge_band`] (pixels near a
//!   colour or luminance edge of the truth) and [`chroma_error`] (mean
//!   `sum_c |c/P out - c/P truth|` in a band).
//!
//! Truth planes use the demosaicer's output convention: R, G, B, P in DN minus black, so an
//! output can be compared with its truth sample by sample.

use mesopic_pipeline::{CfaTile, Channel, Plane, Rgbp};
use std::fmt;

/// The paper's camera (Bobcat IGV-B1320T): 1320 x 736 photosites.
pub const CHART_WIDTH: usize = 1320;
/// See [`CHART_WIDTH`].
pub const CHART_HEIGHT: usize = 736;
/// A 12-bit sensor, as the paper's camera delivers.
pub const BIT_DEPTH: u8 = 12;
/// The black level of the test sensor: a typical offset of a 12-bit machine-vision camera.
pub const BLACK: u16 = 64;
/// The white (saturation) level: the 12-bit maximum.
pub const WHITE: u16 = 4095;
/// The PSNR peak: the largest value an output plane can hold (white - black).
pub const PEAK: u16 = WHITE - BLACK;

/// DN of a colour channel for reflectance 1: half the 12-bit range, leaving P (which collects
/// all three bands) head-room below white.
pub const COLOUR_FULL_SCALE: f32 = 2000.0;
/// P relative to the sum of the colour channels: the panchromatic filter passes every band, but
/// each colour filter's band only partly; 0.6 x 3 = 1.8 times a colour channel on grey, so a
/// white surface gives P = 3600 DN, below the 4031 DN peak.
pub const P_GAIN: f32 = 0.6;

/// A problem with the arguments of a scene function (sizes that do not match, a bad fraction).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneError(pub String);

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SceneError {}

/// A small seeded generator (splitmix64): deterministic across platforms, no crate needed.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator whose sequence is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        // Why these constants: splitmix64's golden-ratio increment and its two mixing
        // multipliers (Steele, Lea & Flood 2014).
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// A uniform number in `[0, 1)` (53 random bits).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The RGBP values (DN above black, unrounded) of a surface of reflectance `rgb`.
pub fn rgbp_of(rgb: [f32; 3]) -> [f32; 4] {
    let [r, g, b] = rgb.map(|v| v.clamp(0.0, 1.0) * COLOUR_FULL_SCALE);
    [r, g, b, P_GAIN * (r + g + b)]
}

/// A reflectance image being drawn: shapes are painted in order, each blended by the fraction
/// of the pixel it covers (so edges are anti-aliased as a lens and a pixel's area would do).
pub struct Canvas {
    width: usize,
    height: usize,
    rgb: Vec<[f32; 3]>,
}

/// Sub-samples per pixel side for shapes without an exact coverage formula: 8 x 8 = 64 levels
/// of coverage, finer than the 12-bit steps matter for these tests' edges.
const SUPERSAMPLE: usize = 8;

impl Canvas {
    /// A canvas filled with reflectance `background`.
    pub fn new(width: usize, height: usize, background: [f32; 3]) -> Self {
        Canvas {
            width,
            height,
            rgb: vec![background; width * height],
        }
    }

    fn blend(&mut self, x: usize, y: usize, a: f32, colour: [f32; 3]) {
        if a <= 0.0 {
            return;
        }
        let p = &mut self.rgb[y * self.width + x];
        for (v, c) in p.iter_mut().zip(colour) {
            *v = *v * (1.0 - a) + c * a;
        }
    }

    /// Pixel index range covered (even partly) by `[lo, hi)` along an axis of `n` pixels.
    fn span(lo: f64, hi: f64, n: usize) -> std::ops::Range<usize> {
        let a = lo.floor().max(0.0) as usize;
        let b = (hi.ceil().max(0.0) as usize).min(n);
        a.min(b)..b
    }

    /// Paints the axis-aligned rectangle `[x0, x1) x [y0, y1)` (pixel (i, j) covers
    /// `[i, i+1) x [j, j+1)`), with exact area coverage at its edges.
    pub fn rect(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, colour: [f32; 3]) {
        let overlap =
            |lo: f64, hi: f64, i: usize| (hi.min(i as f64 + 1.0) - lo.max(i as f64)).max(0.0);
        for y in Self::span(y0, y1, self.height) {
            let cy = overlap(y0, y1, y);
            for x in Self::span(x0, x1, self.width) {
                let a = (overlap(x0, x1, x) * cy) as f32;
                self.blend(x, y, a, colour);
            }
        }
    }

    /// Paints the set `inside(x, y)` within the bounding box `[x0, x1) x [y0, y1)`, its
    /// coverage estimated on a `SUPERSAMPLE^2` grid in each pixel.
    pub fn shape(
        &mut self,
        bbox: (f64, f64, f64, f64),
        colour: [f32; 3],
        inside: impl Fn(f64, f64) -> bool,
    ) {
        let (x0, y0, x1, y1) = bbox;
        let s = SUPERSAMPLE;
        for y in Self::span(y0, y1, self.height) {
            for x in Self::span(x0, x1, self.width) {
                let mut hits = 0;
                for sy in 0..s {
                    for sx in 0..s {
                        let px = x as f64 + (sx as f64 + 0.5) / s as f64;
                        let py = y as f64 + (sy as f64 + 0.5) / s as f64;
                        let in_box = px >= x0 && px < x1 && py >= y0 && py < y1;
                        if in_box && inside(px, py) {
                            hits += 1;
                        }
                    }
                }
                self.blend(x, y, hits as f32 / (s * s) as f32, colour);
            }
        }
    }

    /// The truth planes: [`rgbp_of`] each pixel, rounded to DN and capped at [`PEAK`].
    pub fn to_rgbp(&self) -> Rgbp<u16> {
        let mut out = Rgbp::new(self.width, self.height);
        for (i, &rgb) in self.rgb.iter().enumerate() {
            let v = rgbp_of(rgb);
            for c in Channel::ALL {
                out.planes[c.index()].data_mut()[i] = v[c.index()].round().min(PEAK as f32) as u16;
            }
        }
        out
    }
}

/// A smooth scene: a diagonal grey ramp plus colour blobs a few hundred pixels wide. Every
/// channel changes by a few DN per pixel at most, so a demosaic should recover it almost
/// exactly.
pub fn smooth_scene(width: usize, height: usize) -> Rgbp<u16> {
    // Blobs: centre (fractions of the size), sigma in pixels, reflectance added per channel.
    // Why these: saturated hues of both signs, sigma 90-200 px (well below the CFA's Nyquist
    // frequency of a 4-pixel tile), overlapping so that hue changes across the frame.
    const BLOBS: [((f32, f32), f32, [f32; 3]); 6] = [
        ((0.2, 0.3), 120.0, [0.45, -0.1, -0.1]),
        ((0.55, 0.25), 160.0, [-0.1, 0.4, -0.05]),
        ((0.8, 0.6), 140.0, [-0.1, -0.05, 0.5]),
        ((0.35, 0.75), 200.0, [0.3, 0.3, -0.15]),
        ((0.65, 0.8), 90.0, [0.25, -0.1, 0.35]),
        ((0.9, 0.15), 110.0, [-0.15, 0.3, 0.3]),
    ];
    let mut canvas = Canvas::new(width, height, [0.0; 3]);
    for y in 0..height {
        for x in 0..width {
            let (u, v) = (x as f32 / width as f32, y as f32 / height as f32);
            // A ramp from dark grey (0.1) to light grey (0.55), tinted slightly warm to cool.
            let base = 0.1 + 0.3 * u + 0.15 * v;
            let mut rgb = [base + 0.05 * v, base, base + 0.05 * u];
            for &((cx, cy), sigma, add) in &BLOBS {
                let dx = x as f32 - cx * width as f32;
                let dy = y as f32 - cy * height as f32;
                let g = (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp();
                for (c, a) in rgb.iter_mut().zip(add) {
                    *c += a * g;
                }
            }
            // Keep every channel lit: the ratio of a black channel means nothing.
            canvas.rgb[y * width + x] = rgb.map(|c| c.clamp(0.03, 0.95));
        }
    }
    canvas.to_rgbp()
}

/// Reflectances of the chart. Why these values: paper-like white and ink (0.9 and 0.06, a
/// contrast of 15:1, like a printed chart), a mid grey (2:1 against the paper), a dark grey at
/// a quarter of the paper (ISO 12233:2014's 4:1 edge contrast), and colours as saturated as
/// print gets while keeping every channel at least 5% lit.
pub mod ink {
    pub const WHITE: [f32; 3] = [0.9, 0.9, 0.9];
    pub const BLACK: [f32; 3] = [0.06, 0.06, 0.06];
    pub const GREY: [f32; 3] = [0.45, 0.45, 0.45];
    pub const DARK_GREY: [f32; 3] = [0.225, 0.225, 0.225];
    pub const RED: [f32; 3] = [0.8, 0.06, 0.06];
    pub const GREEN: [f32; 3] = [0.06, 0.7, 0.08];
    pub const BLUE: [f32; 3] = [0.06, 0.1, 0.8];
    pub const CYAN: [f32; 3] = [0.06, 0.65, 0.75];
    pub const MAGENTA: [f32; 3] = [0.75, 0.06, 0.7];
    pub const YELLOW: [f32; 3] = [0.85, 0.8, 0.06];
    pub const ORANGE: [f32; 3] = [0.9, 0.4, 0.05];
}

/// 5 x 7 block glyphs (rows top to bottom, bit 4 = left column) of the letters the chart
/// writes.
fn glyph(c: char) -> [u8; 7] {
    match c {
        'M' => [
            0b10001, 0b11011, 0b10101, 0b10101, 0b10001, 0b10001, 0b10001,
        ],
        'E' => [
            0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b11111,
        ],
        'S' => [
            0b01111, 0b10000, 0b10000, 0b01110, 0b00001, 0b00001, 0b11110,
        ],
        'O' => [
            0b01110, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110,
        ],
        'P' => [
            0b11110, 0b10001, 0b10001, 0b11110, 0b10000, 0b10000, 0b10000,
        ],
        'I' => [
            0b11111, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b11111,
        ],
        'C' => [
            0b01111, 0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b01111,
        ],
        'R' => [
            0b11110, 0b10001, 0b10001, 0b11110, 0b10100, 0b10010, 0b10001,
        ],
        'G' => [
            0b01111, 0b10000, 0b10000, 0b10011, 0b10001, 0b10001, 0b01111,
        ],
        'B' => [
            0b11110, 0b10001, 0b10001, 0b11110, 0b10001, 0b10001, 0b11110,
        ],
        _ => [0; 7],
    }
}

/// Writes `text` with block letters of stroke `s` px (one glyph cell = an `s x s` rectangle)
/// from (x, y); letters are 6 cells apart.
fn text(canvas: &mut Canvas, x: f64, y: f64, s: f64, text: &str, colour: [f32; 3]) {
    for (k, ch) in text.chars().enumerate() {
        let gx = x + k as f64 * 6.0 * s;
        for (row, bits) in glyph(ch).iter().enumerate() {
            for col in 0..5 {
                if bits & (1 << (4 - col)) != 0 {
                    let (cx, cy) = (gx + col as f64 * s, y + row as f64 * s);
                    canvas.rect(cx, cy, cx + s, cy + s, colour);
                }
            }
        }
    }
}

/// Paints `bars` parallel bars `w` px wide with gaps of `w`, each `len` px long, centred on
/// `(cx, cy)` and turned by `angle` radians (0: the bars are vertical, side by side along x).
fn line_group(
    c: &mut Canvas,
    (cx, cy): (f64, f64),
    w: f64,
    bars: usize,
    len: f64,
    angle: f64,
    colour: [f32; 3],
) {
    let across = (2 * bars - 1) as f64 * w;
    let (sin, cos) = angle.sin_cos();
    // Half the bounding box: the corners (+-across/2, +-len/2) turned by angle.
    let hx = (across * cos.abs() + len * sin.abs()) / 2.0;
    let hy = (across * sin.abs() + len * cos.abs()) / 2.0;
    c.shape((cx - hx, cy - hy, cx + hx, cy + hy), colour, |x, y| {
        let (dx, dy) = (x - cx, y - cy);
        let u = dx * cos + dy * sin + across / 2.0;
        let v = -dx * sin + dy * cos;
        (0.0..across).contains(&u) && v.abs() < len / 2.0 && (u / w).floor() as i64 % 2 == 0
    });
}

/// A square of side `side` centred on `(cx, cy)`, turned by `angle` radians: the slanted edge
/// of ISO 12233.
fn slanted_square(c: &mut Canvas, (cx, cy): (f64, f64), side: f64, angle: f64, colour: [f32; 3]) {
    let (sin, cos) = angle.sin_cos();
    let r = side * std::f64::consts::FRAC_1_SQRT_2 + 1.0;
    c.shape((cx - r, cy - r, cx + r, cy + r), colour, |x, y| {
        let (dx, dy) = (x - cx, y - cy);
        let (u, v) = (dx * cos + dy * sin, -dx * sin + dy * cos);
        u.abs() < side / 2.0 && v.abs() < side / 2.0
    });
}

/// One element of the chart: what it is and the box `[x0, y0, x1, y1)` (px) that holds it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChartElement {
    pub name: &'static str,
    pub bbox: [usize; 4],
}

const fn element(name: &'static str, bbox: [usize; 4]) -> ChartElement {
    ChartElement { name, bbox }
}

/// Where [`resolution_chart`] draws: every pixel outside these boxes is plain paper
/// ([`ink::WHITE`]). The boxes do not overlap, and within 6 px of its edge a box holds only
/// paper (or the grey panel that the two colour boxes share), so that [`error_by_element`]
/// charges each element with the demosaic errors it causes (they spread 2-4 px from an edge).
pub const CHART_ELEMENTS: [ChartElement; 10] = [
    element("title RGBP, stroke 4 px", [32, 24, 140, 66]),
    element("text MESOPIC, strokes 2 and 1 px", [32, 66, 136, 112]),
    element("1 px line groups", [32, 160, 140, 196]),
    element("2 px line groups", [32, 196, 140, 236]),
    element("3 px line groups", [32, 236, 140, 278]),
    element("4 px line groups", [32, 278, 140, 320]),
    element("Siemens star", [604, 144, 716, 256]),
    element("slanted edges", [996, 76, 1264, 204]),
    element("colour patches on grey", [352, 480, 544, 640]),
    element("colour-on-colour edges", [544, 480, 744, 640]),
];

/// The resolution chart, 1320 x 736 ([`CHART_WIDTH`] x [`CHART_HEIGHT`]), laid out like a
/// printed resolution chart (ISO 12233 / USAF 1951 style) filling the frame: plain paper with
/// compact elements (their boxes: [`CHART_ELEMENTS`]; 8% of the pixels are not paper, the
/// four rows of line groups take 1.8% of the area and their bars 0.1%):
///
/// - top left: the title "RGBP" in black block letters of stroke 4 px, "MESOPIC" below in
///   stroke 2 and 1 px;
/// - below: line groups of 3 black bars (as on a USAF 1951 target) 1, 2, 3 and 4 px wide with
///   equal gaps, 16 px long, vertical, horizontal and at 45 degrees (width measured across the
///   bar), one row per width;
/// - top middle: a Siemens star of 12 black spokes, radius 48 px, centred on (660, 200);
/// - top right: two slanted-edge squares of 80 px turned by 5 degrees, dark grey (4:1 against
///   the paper, ISO 12233:2014's contrast) and mid grey (2:1);
/// - bottom middle, on a mid-grey panel: six saturated patches of 32 px (red, green, blue,
///   cyan, magenta, yellow) and colour-on-colour edges (red beside green, blue above yellow,
///   a square split along its diagonal between orange and cyan).
///
/// Why these proportions: a camera sees a chart as mostly resolvable area, and a demosaic's
/// error on it is the error of its few fine elements. A frame dense with pixel-sharp gratings
/// is dominated by their aliasing (an earlier chart reached 28.4 dB at best), which hides what
/// a denoiser does; here the clean chart comes back at about 38 dB (paper method), so 1%
/// salt-and-pepper (about 27 dB undenoised) dominates the noisy error, as in the prototype the
/// acceptance bounds come from (model.md section 1). No lens blur is applied: each pixel holds
/// the exact fraction of its area that a shape covers, the hardest case for a demosaic's
/// colour. (A Gaussian lens PSF of sigma 0.3 px, diffraction at about f/7 on 5.5 um pixels,
/// raised a draft's PSNRs by about 1.5 dB but its paper/bilinear chroma-error ratio from 0.40
/// to 0.47: blur hides the false colour that the ratio restore exists to remove.)
pub fn resolution_chart() -> Rgbp<u16> {
    use std::f64::consts::{FRAC_PI_4, PI};
    let mut c = Canvas::new(CHART_WIDTH, CHART_HEIGHT, ink::WHITE);

    // Title and text.
    text(&mut c, 40.0, 32.0, 4.0, "RGBP", ink::BLACK);
    text(&mut c, 40.0, 72.0, 2.0, "MESOPIC", ink::BLACK);
    text(&mut c, 40.0, 96.0, 1.0, "MESOPIC", ink::BLACK);

    // Line groups: one row per width (top edge at `top`), vertical bars from x 40, horizontal
    // bars from x 72, the diagonal group centred on x 120.
    for (w, top) in [(1.0, 168.0), (2.0, 206.0), (3.0, 246.0), (4.0, 290.0)] {
        for k in 0..3 {
            let o = k as f64 * 2.0 * w;
            c.rect(40.0 + o, top, 40.0 + o + w, top + 16.0, ink::BLACK);
            c.rect(72.0, top + o, 88.0, top + o + w, ink::BLACK);
        }
        line_group(
            &mut c,
            (120.0, top + 8.0),
            w,
            3,
            16.0,
            FRAC_PI_4,
            ink::BLACK,
        );
    }

    // Siemens star: 12 black spokes (24 sectors) on the paper.
    let (sx, sy, radius) = (660.0, 200.0, 48.0);
    c.shape(
        (sx - radius, sy - radius, sx + radius, sy + radius),
        ink::BLACK,
        |x, y| {
            let (dx, dy) = (x - sx, y - sy);
            let sector = ((dy.atan2(dx) + PI) / (2.0 * PI) * 24.0).floor() as i64;
            dx.hypot(dy) < radius && sector % 2 == 0
        },
    );

    // Slanted edges: squares turned by ISO 12233's 5 degrees.
    let slant = 5f64.to_radians();
    slanted_square(&mut c, (1060.0, 140.0), 80.0, slant, ink::DARK_GREY);
    slanted_square(&mut c, (1200.0, 140.0), 80.0, -slant, ink::GREY);

    // The grey panel of the colour elements.
    c.rect(360.0, 488.0, 736.0, 632.0, ink::GREY);
    // Saturated patches: two rows of three.
    let patches = [
        ink::RED,
        ink::GREEN,
        ink::BLUE,
        ink::CYAN,
        ink::MAGENTA,
        ink::YELLOW,
    ];
    for (k, &col) in patches.iter().enumerate() {
        let (x, y) = (384.0 + (k % 3) as f64 * 48.0, 508.0 + (k / 3) as f64 * 56.0);
        c.rect(x, y, x + 32.0, y + 32.0, col);
    }
    // Colour-on-colour edges: red beside green, blue above yellow, and a square split along
    // its diagonal, orange below-left and cyan above-right.
    c.rect(560.0, 504.0, 600.0, 552.0, ink::RED);
    c.rect(600.0, 504.0, 640.0, 552.0, ink::GREEN);
    c.rect(560.0, 568.0, 640.0, 592.0, ink::BLUE);
    c.rect(560.0, 592.0, 640.0, 616.0, ink::YELLOW);
    let (dx0, dy0) = (664.0, 504.0);
    c.rect(dx0, dy0, dx0 + 56.0, dy0 + 56.0, ink::ORANGE);
    c.shape((dx0, dy0, dx0 + 56.0, dy0 + 56.0), ink::CYAN, |x, y| {
        (x - dx0) > (y - dy0)
    });
    c.to_rgbp()
}

/// The raw mosaic of `truth` through `tile`: at each photosite the truth of its channel plus
/// `black`, capped at `white`; tightly packed (stride = width).
pub fn mosaic(truth: &Rgbp<u16>, tile: &CfaTile, black: u16, white: u16) -> Vec<u16> {
    let w = truth.width();
    (0..w * truth.height())
        .map(|i| {
            let c = tile.channel_at(i % w, i / w);
            truth.plane(c).data()[i].saturating_add(black).min(white)
        })
        .collect()
}

/// Sets about `fraction` of the samples, at random positions fixed by `seed`, to 0 (half of
/// them) or `white` (the other half): salt-and-pepper noise. Returns how many were set.
pub fn salt_and_pepper(
    data: &mut [u16],
    fraction: f64,
    white: u16,
    seed: u64,
) -> Result<usize, SceneError> {
    if !(0.0..=1.0).contains(&fraction) {
        return Err(SceneError(format!(
            "salt-and-pepper fraction {fraction} is not in [0, 1]"
        )));
    }
    let mut rng = Rng::new(seed);
    let mut n = 0;
    for v in data.iter_mut() {
        let u = rng.unit();
        if u < fraction {
            *v = if u < fraction / 2.0 { 0 } else { white };
            n += 1;
        }
    }
    Ok(n)
}

fn same_size(a: &Rgbp<u16>, b: &Rgbp<u16>) -> Result<(), SceneError> {
    if (a.width(), a.height()) != (b.width(), b.height()) {
        return Err(SceneError(format!(
            "planes of {}x{} compared with a truth of {}x{}",
            a.width(),
            a.height(),
            b.width(),
            b.height()
        )));
    }
    Ok(())
}

fn interior(
    w: usize,
    h: usize,
    border: usize,
) -> Result<(std::ops::Range<usize>, std::ops::Range<usize>), SceneError> {
    if 2 * border >= w || 2 * border >= h {
        return Err(SceneError(format!(
            "a border of {border} px leaves nothing of {w}x{h}"
        )));
    }
    Ok((border..w - border, border..h - border))
}

/// PSNR in dB of `out` against `truth` over all four planes, `10 log10(peak^2 / MSE)`, leaving
/// out `border` pixels on every side; infinite for identical planes.
pub fn psnr(
    out: &Rgbp<u16>,
    truth: &Rgbp<u16>,
    peak: u16,
    border: usize,
) -> Result<f64, SceneError> {
    same_size(out, truth)?;
    let (xs, ys) = interior(out.width(), out.height(), border)?;
    let (mut sum, mut n) = (0f64, 0usize);
    for c in Channel::ALL {
        for y in ys.clone() {
            let (o, t) = (
                &out.plane(c).row(y)[xs.clone()],
                &truth.plane(c).row(y)[xs.clone()],
            );
            for (&a, &b) in o.iter().zip(t) {
                let d = a as f64 - b as f64;
                sum += d * d;
            }
            n += xs.len();
        }
    }
    let mse = sum / n as f64;
    Ok(if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (peak as f64 * peak as f64 / mse).log10()
    })
}

/// Each element's share of the mean squared error of `out` against `truth` (all four planes,
/// `border` px left out on every side, as [`psnr`] measures): entry `k` is the sum of squared
/// errors inside `elements[k].bbox` (a pixel in several boxes counts for the first) over the
/// number of samples measured in the whole image; one more entry, last, holds the rest. The
/// entries add up to the MSE behind [`psnr`], so they show where a PSNR is lost.
pub fn error_by_element(
    out: &Rgbp<u16>,
    truth: &Rgbp<u16>,
    elements: &[ChartElement],
    border: usize,
) -> Result<Vec<f64>, SceneError> {
    same_size(out, truth)?;
    let (xs, ys) = interior(out.width(), out.height(), border)?;
    let mut sums = vec![0f64; elements.len() + 1];
    for y in ys.clone() {
        for x in xs.clone() {
            let k = elements
                .iter()
                .position(|e| {
                    let [x0, y0, x1, y1] = e.bbox;
                    (x0..x1).contains(&x) && (y0..y1).contains(&y)
                })
                .unwrap_or(elements.len());
            for c in Channel::ALL {
                let d = out.plane(c).row(y)[x] as f64 - truth.plane(c).row(y)[x] as f64;
                sums[k] += d * d;
            }
        }
    }
    let n = (xs.len() * ys.len() * Channel::ALL.len()) as f64;
    Ok(sums.into_iter().map(|s| s / n).collect())
}

/// Luminance step that makes an edge: 1% of the 12-bit peak (40 DN), far above the largest
/// per-pixel change of the smooth parts (a few DN) and below the weakest chart edge.
pub const EDGE_LUMINANCE_DN: f32 = 40.0;
/// Colour step that makes an edge: a change of 0.05 in `sum_c |c/P|` between neighbours (grey
/// has c/P = 0.56 per channel; the chart's colour edges change it by 0.5 or more).
pub const EDGE_CHROMA: f32 = 0.05;
/// P below this many DN is too dark for a meaningful ratio c/P: 1% of the peak, well above the
/// output's rounding step and below every surface of the scenes (ink black has P = 216 DN).
pub const CHROMA_P_FLOOR: f32 = 40.0;

/// `c / P` of channel `c` at index `i`, with P at least [`CHROMA_P_FLOOR`].
fn ratio(planes: &Rgbp<u16>, c: Channel, i: usize) -> f32 {
    planes.plane(c).data()[i] as f32
        / (planes.plane(Channel::P).data()[i] as f32).max(CHROMA_P_FLOOR)
}

/// Whether pixels `i` and `j` of `truth` straddle an edge: any channel differs by more than
/// [`EDGE_LUMINANCE_DN`], or the chromaticity `c/P` by more than [`EDGE_CHROMA`] (summed).
fn is_edge(truth: &Rgbp<u16>, i: usize, j: usize) -> bool {
    let lum = Channel::ALL.iter().any(|&c| {
        let d = truth.plane(c).data();
        (d[i] as f32 - d[j] as f32).abs() > EDGE_LUMINANCE_DN
    });
    let chroma: f32 = Channel::COLOURS
        .iter()
        .map(|&c| (ratio(truth, c, i) - ratio(truth, c, j)).abs())
        .sum();
    lum || chroma > EDGE_CHROMA
}

/// The pixels within `radius` px (in x and in y, a square) of an edge of `truth` (a gradient
/// threshold between 4-neighbours, see [`is_edge`]), leaving out `border` pixels on every side.
pub fn edge_band(
    truth: &Rgbp<u16>,
    radius: usize,
    border: usize,
) -> Result<Plane<bool>, SceneError> {
    let (w, h) = (truth.width(), truth.height());
    interior(w, h, border)?;
    let mut edge = Plane::<bool>::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if x + 1 < w && is_edge(truth, i, i + 1) {
                edge.data_mut()[i] = true;
                edge.data_mut()[i + 1] = true;
            }
            if y + 1 < h && is_edge(truth, i, i + w) {
                edge.data_mut()[i] = true;
                edge.data_mut()[i + w] = true;
            }
        }
    }
    // Dilate: first along rows, then along columns (a square of side 2 * radius + 1).
    let mut rows = Plane::<bool>::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (a, b) = (x.saturating_sub(radius), (x + radius + 1).min(w));
            rows.row_mut(y)[x] = edge.row(y)[a..b].iter().any(|&e| e);
        }
    }
    let mut band = Plane::<bool>::new(w, h);
    for y in border..h - border {
        let (a, b) = (y.saturating_sub(radius), (y + radius + 1).min(h));
        for x in border..w - border {
            band.row_mut(y)[x] = (a..b).any(|yy| rows.row(yy)[x]);
        }
    }
    Ok(band)
}

/// Mean over the pixels of `band` of `sum_{c in R,G,B} |c/P (out) - c/P (truth)|`, P at least
/// [`CHROMA_P_FLOOR`] on both sides.
pub fn chroma_error(
    out: &Rgbp<u16>,
    truth: &Rgbp<u16>,
    band: &Plane<bool>,
) -> Result<f64, SceneError> {
    same_size(out, truth)?;
    if (band.width(), band.height()) != (truth.width(), truth.height()) {
        return Err(SceneError(format!(
            "a band of {}x{} for a truth of {}x{}",
            band.width(),
            band.height(),
            truth.width(),
            truth.height()
        )));
    }
    let (mut sum, mut n) = (0f64, 0usize);
    for (i, _) in band.data().iter().enumerate().filter(|(_, &b)| b) {
        for c in Channel::COLOURS {
            sum += (ratio(out, c, i) - ratio(truth, c, i)).abs() as f64;
        }
        n += 1;
    }
    if n == 0 {
        return Err(SceneError("the edge band is empty".into()));
    }
    Ok(sum / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rectangle_coverage_is_exact_at_fractional_edges() {
        let mut c = Canvas::new(4, 3, [0.0; 3]);
        // Covers half of columns 0 and 2, all of column 1; all of row 1 only.
        c.rect(0.5, 1.0, 2.5, 2.0, [1.0, 0.5, 0.0]);
        let at = |x: usize, y: usize| c.rgb[y * 4 + x];
        assert_eq!(at(0, 1), [0.5, 0.25, 0.0]);
        assert_eq!(at(1, 1), [1.0, 0.5, 0.0]);
        assert_eq!(at(2, 1), [0.5, 0.25, 0.0]);
        assert_eq!(at(3, 1), [0.0; 3]);
        assert_eq!(at(1, 0), [0.0; 3]);
        // Supersampled: the lower-left triangle of a pixel is half of it.
        let mut c = Canvas::new(1, 1, [0.0; 3]);
        c.shape((0.0, 0.0, 1.0, 1.0), [1.0; 3], |x, y| x < y);
        assert!((c.rgb[0][0] - 28.0 / 64.0).abs() < 1e-6, "{:?}", c.rgb[0]);
    }

    #[test]
    fn rgbp_relation_and_mosaic_pick_the_right_channel() {
        let v = rgbp_of([1.0, 0.5, 0.0]);
        assert_eq!(v[..3], [2000.0, 1000.0, 0.0]);
        assert!(
            (v[3] - 1800.0).abs() < 1e-3,
            "P = 0.6 (R + G + B): {}",
            v[3]
        );
        let mut c = Canvas::new(8, 4, [0.0; 3]);
        for x in 0..8 {
            c.rect(
                x as f64,
                0.0,
                x as f64 + 1.0,
                4.0,
                [0.1 * x as f32, 0.05, 0.2],
            );
        }
        let truth = c.to_rgbp();
        let tile = CfaTile::default();
        let raw = mosaic(&truth, &tile, BLACK, WHITE);
        for y in 0..4 {
            for x in 0..8 {
                let ch = tile.channel_at(x, y);
                assert_eq!(
                    raw[y * 8 + x],
                    truth.plane(ch).row(y)[x] + BLACK,
                    "({x}, {y})"
                );
            }
        }
        // (0, 0) is P, (1, 0) is G, (3, 0) is R, (0, 3) is B in SCF1WGWR.
        assert_eq!(raw[0], 64 + (0.6f32 * (0.0 + 100.0 + 400.0)).round() as u16);
        assert_eq!(raw[1], 64 + 100);
        assert_eq!(raw[3], 64 + (0.3 * 2000.0f32).round() as u16);
        assert_eq!(raw[3 * 8], 64 + 400);
    }

    #[test]
    fn salt_and_pepper_is_seeded_and_about_the_fraction() {
        let mut a = vec![1000u16; 200_000];
        let mut b = a.clone();
        let n = salt_and_pepper(&mut a, 0.01, WHITE, 5).unwrap();
        assert_eq!(salt_and_pepper(&mut b, 0.01, WHITE, 5).unwrap(), n);
        assert_eq!(a, b, "same seed, same positions");
        // Binomial(200000, 0.01): mean 2000, sd 44.5; 5 sd either side.
        assert!((1778..=2222).contains(&n), "{n}");
        let zeros = a.iter().filter(|&&v| v == 0).count();
        let whites = a.iter().filter(|&&v| v == WHITE).count();
        assert_eq!(zeros + whites, n);
        assert!(
            (zeros as f64 / n as f64 - 0.5).abs() < 0.06,
            "{zeros} of {n}"
        );
        assert!(salt_and_pepper(&mut a, 1.5, WHITE, 5).is_err());
    }

    #[test]
    fn psnr_of_a_known_error() {
        let truth = smooth_scene(40, 20);
        assert_eq!(psnr(&truth, &truth, PEAK, 4).unwrap(), f64::INFINITY);
        // An error of 4 DN in one plane everywhere: MSE = 16 / 4 = 4 over all four planes.
        let mut out = truth.clone();
        out.planes[2].data_mut().iter_mut().for_each(|v| *v += 4);
        let want = 10.0 * (4031.0f64 * 4031.0 / 4.0).log10();
        assert!((psnr(&out, &truth, PEAK, 4).unwrap() - want).abs() < 1e-9);
        // An error only in the border is not counted.
        let mut out = truth.clone();
        out.planes[0].data_mut()[0] = 0;
        assert_eq!(psnr(&out, &truth, PEAK, 4).unwrap(), f64::INFINITY);
        assert!(psnr(&out, &truth, PEAK, 10).is_err());
        assert!(psnr(&smooth_scene(8, 8), &truth, PEAK, 0).is_err());
    }

    #[test]
    fn edge_band_is_the_radius_around_a_step_and_chroma_error_is_known() {
        // A grey-to-white step at x 9|10 (rows 0-9) and y 9|10 (x >= 10); grey rows 10-19;
        // then red (rows 20-29) over green (rows 30-39): edges at y 19|20 and 29|30.
        let mut c = Canvas::new(30, 40, ink::GREY);
        c.rect(10.0, 0.0, 30.0, 10.0, ink::WHITE);
        c.rect(0.0, 20.0, 30.0, 40.0, [0.5, 0.1, 0.1]);
        c.rect(0.0, 30.0, 30.0, 40.0, [0.1, 0.5, 0.1]);
        let truth = c.to_rgbp();
        let band = edge_band(&truth, 3, 2).unwrap();
        let b = |x: usize, y: usize| band.row(y)[x];
        // The vertical step marks columns 9 and 10; 3 px more on each side: x 6-13.
        assert!(!b(5, 5) && b(6, 5) && b(13, 5) && !b(14, 5));
        // Rows 19, 20 and 29, 30 are marked: bands 16-23 and 26-33.
        assert!(!b(3, 15) && b(3, 16) && b(3, 23) && !b(3, 24) && !b(3, 25));
        assert!(b(3, 26) && b(3, 33) && !b(3, 34));
        assert!(!b(1, 20), "border left out");
        // Chroma error of the truth is zero; a known offset gives a known error.
        assert_eq!(chroma_error(&truth, &truth, &band).unwrap(), 0.0);
        let mut out = truth.clone();
        out.planes[0].data_mut().iter_mut().for_each(|v| *v += 100);
        let want: f64 = band
            .data()
            .iter()
            .enumerate()
            .filter(|(_, &e)| e)
            .map(|(i, _)| 100.0 / truth.planes[3].data()[i] as f64)
            .sum::<f64>()
            / band.data().iter().filter(|&&e| e).count() as f64;
        assert!((chroma_error(&out, &truth, &band).unwrap() - want).abs() < 1e-5);
    }

    #[test]
    fn chart_has_its_surfaces_where_the_layout_says() {
        let chart = resolution_chart();
        assert_eq!((chart.width(), chart.height()), (CHART_WIDTH, CHART_HEIGHT));
        let dn = |ink: [f32; 3]| rgbp_of(ink).map(|v| v.round() as u16);
        let at = |x: usize, y: usize| Channel::ALL.map(|c| chart.plane(c).row(y)[x]);
        let (paper, black) = (dn(ink::WHITE), dn(ink::BLACK));
        let expect = [
            // (x, y, surface, what)
            (5, 5, paper, "paper"),
            // "R" of the title: top row 11110 of 4 px cells from (40, 32).
            (41, 33, black, "R, first cell"),
            (57, 33, paper, "R, fifth cell (blank)"),
            // 1 px vertical group: bars at x 40, 42, 44 over y 168-183.
            (40, 176, black, "1 px bar"),
            (41, 176, paper, "1 px gap"),
            (44, 176, black, "third 1 px bar"),
            (45, 176, paper, "after the 1 px group"),
            // 4 px horizontal group from y 290: bars 290-293, 298-301; gap 294-297.
            (80, 293, black, "4 px bar"),
            (80, 294, paper, "4 px gap"),
            (80, 298, black, "second 4 px bar"),
            // Star centred on (660, 200): sector 0 (black) and 1 (paper) at radius 30.
            (630, 196, black, "star spoke"),
            (632, 188, paper, "star gap"),
            (1060, 140, dn(ink::DARK_GREY), "dark slanted square"),
            (1200, 140, dn(ink::GREY), "grey slanted square"),
            (370, 495, dn(ink::GREY), "grey panel"),
            (400, 524, dn(ink::RED), "red patch"),
            (500, 580, dn(ink::YELLOW), "yellow patch"),
            (590, 520, dn(ink::RED), "red of red|green"),
            (610, 520, dn(ink::GREEN), "green of red|green"),
            (600, 580, dn(ink::BLUE), "blue of blue/yellow"),
            (600, 600, dn(ink::YELLOW), "yellow of blue/yellow"),
            (670, 550, dn(ink::ORANGE), "orange half of the diagonal"),
            (715, 510, dn(ink::CYAN), "cyan half of the diagonal"),
        ];
        for (x, y, want, what) in expect {
            assert_eq!(at(x, y), want, "{what} at ({x}, {y})");
        }
        // P = 0.6 (R + G + B) on every pixel, to rounding.
        for i in (0..CHART_WIDTH * CHART_HEIGHT).step_by(97) {
            let s: f32 = Channel::COLOURS
                .iter()
                .map(|&c| chart.plane(c).data()[i] as f32)
                .sum();
            let p = chart.plane(Channel::P).data()[i] as f32;
            assert!((p - P_GAIN * s).abs() <= 1.5, "pixel {i}: P {p}, R+G+B {s}");
        }
    }

    #[test]
    fn chart_elements_hold_everything_drawn_and_are_apart() {
        let chart = resolution_chart();
        let at = |x: usize, y: usize| Channel::ALL.map(|c| chart.plane(c).row(y)[x]);
        let paper = rgbp_of(ink::WHITE).map(|v| v.round() as u16);
        let panel = rgbp_of(ink::GREY).map(|v| v.round() as u16);
        let inside = |e: &ChartElement, x: usize, y: usize| {
            let [x0, y0, x1, y1] = e.bbox;
            (x0..x1).contains(&x) && (y0..y1).contains(&y)
        };
        // Why 6 px: the reach of the demosaic's errors (tents of 2-4 px) plus a margin.
        const RING: usize = 6;
        let mut drawn = [0usize; CHART_ELEMENTS.len()];
        for y in 0..CHART_HEIGHT {
            for x in 0..CHART_WIDTH {
                let holders: Vec<usize> = (0..CHART_ELEMENTS.len())
                    .filter(|&k| inside(&CHART_ELEMENTS[k], x, y))
                    .collect();
                assert!(holders.len() <= 1, "({x}, {y}) is in boxes {holders:?}");
                let v = at(x, y);
                match holders.first() {
                    None => assert_eq!(v, paper, "({x}, {y}) is in no box but not paper"),
                    Some(&k) => {
                        let [x0, y0, x1, y1] = CHART_ELEMENTS[k].bbox;
                        let near_edge =
                            x < x0 + RING || y < y0 + RING || x + RING >= x1 || y + RING >= y1;
                        if near_edge {
                            assert!(
                                v == paper || v == panel,
                                "({x}, {y}) within {RING} px of the edge of {:?}: {v:?}",
                                CHART_ELEMENTS[k].name
                            );
                        }
                        if v != paper && v != panel {
                            drawn[k] += 1;
                        }
                    }
                }
            }
        }
        for (e, n) in CHART_ELEMENTS.iter().zip(drawn) {
            assert!(n > 0, "{:?} holds nothing", e.name);
        }
    }

    #[test]
    fn error_by_element_adds_up_to_the_mse_and_lands_in_the_right_box() {
        let truth = smooth_scene(40, 20);
        let boxes = [
            ChartElement {
                name: "left",
                bbox: [0, 0, 20, 20],
            },
            ChartElement {
                name: "overlapping, counted second",
                bbox: [10, 0, 30, 20],
            },
        ];
        // An error of 8 DN in R at (5, 5) (left box), 4 DN in P at (15, 5) (both boxes: the
        // first wins), 2 DN in G at (35, 5) (no box), and one in the border (not counted).
        let mut out = truth.clone();
        out.planes[0].row_mut(5)[5] += 8;
        out.planes[3].row_mut(5)[15] += 4;
        out.planes[1].row_mut(5)[35] += 2;
        out.planes[2].row_mut(0)[0] += 100;
        let n = (32 * 12 * 4) as f64;
        let e = error_by_element(&out, &truth, &boxes, 4).unwrap();
        assert_eq!(e, vec![(64.0 + 16.0) / n, 0.0, 4.0 / n]);
        let mse: f64 = e.iter().sum();
        let want = 10.0 * (PEAK as f64 * PEAK as f64 / mse).log10();
        assert!((psnr(&out, &truth, PEAK, 4).unwrap() - want).abs() < 1e-9);
        assert!(error_by_element(&out, &smooth_scene(8, 8), &boxes, 0).is_err());
    }
}
