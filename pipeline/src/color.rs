//! RGBP -> LMSR (paper 3.2, model.md sections 0 and 3): the sensor-to-eye matrix `A`
//! (`b_e = A b_s`), applied with an absolute scale factor to merged radiance planes, and the
//! photopic luminance `Y` that the cone side of the model uses.
//!
//! Units: the merge gives relative radiance (linearised DN per second at unit gain); `scale`
//! (from the calibration's photometer reading) brings `A b_s` to luminance-like units, so L, M,
//! S are cone responses in cd/m^2-like units with `Y = 0.689903 L + 0.348322 M` (CIE 2006 V
//! from LMS) in cd/m^2, and R is scotopic luminance in scotopic cd/m^2.
//!
//! Values are not clamped: the paper's `A` has negative coefficients, so noise in dark pixels
//! can give small negative L, M, S; the later stages decide what to do with them.

use crate::error::PipelineError;
use crate::planes::{Plane, Rgbp};
use crate::radiance::bands;

/// A 4x4 matrix, row-major: `out[i] = sum_j m[i][j] * in[j]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mat4(pub [[f32; 4]; 4]);

impl Mat4 {
    /// The identity (LMSR = RGBP): for tests and for sensors calibrated directly in LMSR.
    pub const IDENTITY: Mat4 = Mat4([
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]);

    /// The paper's Appendix 2 matrix `A` (RGBP of its Kodak sensor to LMSR), copied exactly:
    /// the default until the calibration tool fits one for the sensor in use (Eq. 7).
    pub const PAPER_A: Mat4 = Mat4([
        [-0.1592, 0.5772, -2.2128, 1.7319],
        [-0.5385, 1.7578, -0.9488, 0.6684],
        [-1.0384, -1.5815, 0.6083, 1.1282],
        [2.2845, 4.1602, 3.4431, -2.5556],
    ]);

    /// `self * v`.
    pub fn apply(&self, v: [f32; 4]) -> [f32; 4] {
        std::array::from_fn(|i| {
            let r = &self.0[i];
            r[0] * v[0] + r[1] * v[1] + r[2] * v[2] + r[3] * v[3]
        })
    }
}

/// Photopic luminance from LMS: `Y = l * L + m * M` (S does not contribute to V).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhotopicWeights {
    pub l: f32,
    pub m: f32,
}

impl Default for PhotopicWeights {
    /// CIE 2006 2-degree V(lambda) as a combination of the Stockman & Sharpe cone fundamentals
    /// (model.md section 0): `Y = 0.689903 L + 0.348322 M`.
    fn default() -> Self {
        PhotopicWeights {
            l: 0.689903,
            m: 0.348322,
        }
    }
}

/// RGBP radiance -> absolute LMSR and Y: `LMSR = scale * A * RGBP`, `Y = l L + m M`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorTransform {
    /// RGBP -> LMSR (default [`Mat4::PAPER_A`]).
    pub a: Mat4,
    /// Absolute scale: cd/m^2 per unit of merged relative radiance (calibration; 1 = relative).
    pub scale: f32,
    /// Y from L and M.
    pub photopic: PhotopicWeights,
    /// Row bands run in parallel in the caller's rayon pool; 1 = serial (see `radiance::bands`).
    pub threads: usize,
}

impl Default for ColorTransform {
    fn default() -> Self {
        ColorTransform {
            a: Mat4::PAPER_A,
            scale: 1.0,
            photopic: PhotopicWeights::default(),
            threads: 1,
        }
    }
}

/// The transform folded into five rows (L, M, S, R, Y) of coefficients on R, G, B, P, scale
/// included, for the row kernels.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Coeffs(pub(crate) [[f32; 4]; 5]);

impl ColorTransform {
    /// A transform with matrix `a` and absolute scale `scale`, default Y weights, serial.
    pub fn new(a: Mat4, scale: f32) -> Result<Self, PipelineError> {
        let t = ColorTransform {
            a,
            scale,
            ..ColorTransform::default()
        };
        t.validate()?;
        Ok(t)
    }

    /// Finite coefficients, a positive finite scale, a valid thread count.
    pub fn validate(&self) -> Result<(), PipelineError> {
        if self.a.0.iter().flatten().any(|v| !v.is_finite()) {
            return Err(PipelineError::value(
                "color.a",
                "the RGBP->LMSR matrix has a NaN or infinity",
            ));
        }
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(PipelineError::value(
                "color.scale",
                format!("{}; expected a positive absolute scale factor", self.scale),
            ));
        }
        let (l, m) = (self.photopic.l, self.photopic.m);
        if !(l.is_finite() && m.is_finite()) {
            return Err(PipelineError::value(
                "color.photopic",
                "Y weights must be finite",
            ));
        }
        bands::check_threads(self.threads)
    }

    /// `(scale * A * v, Y)` for one RGBP vector: the reference the row kernels are tested with.
    pub fn pixel(&self, rgbp: [f32; 4]) -> ([f32; 4], f32) {
        let lmsr = self.a.apply(rgbp).map(|v| v * self.scale);
        (lmsr, self.photopic.l * lmsr[0] + self.photopic.m * lmsr[1])
    }

    pub(crate) fn coeffs(&self) -> Coeffs {
        let a = self.a.0;
        let s = self.scale;
        let mut c = [[0.0f32; 4]; 5];
        for (ci, ai) in c.iter_mut().zip(a) {
            *ci = ai.map(|v| s * v);
        }
        let (l, m) = (c[0], c[1]);
        c[4] = std::array::from_fn(|j| self.photopic.l * l[j] + self.photopic.m * m[j]);
        Coeffs(c)
    }

    /// Writes `lmsr` (planes L, M, S, R) and `y` from merged RGBP radiance. All three must be
    /// the same size. Allocates nothing.
    pub fn apply(
        &self,
        rgbp: &Rgbp<f32>,
        lmsr: &mut Rgbp<f32>,
        y: &mut Plane<f32>,
    ) -> Result<(), PipelineError> {
        self.validate()?;
        let (w, h) = (rgbp.width(), rgbp.height());
        check_size("rgbp", rgbp, w, h)?;
        check_size("lmsr", lmsr, w, h)?;
        if y.width() != w || y.height() != h {
            return Err(size_error("y", y.width(), y.height(), w, h));
        }
        let coeffs = self.coeffs();
        let n = bands::rows_per_band(h, self.threads) * w;
        let [l, m, s, r] = &mut lmsr.planes;
        let mut jobs: heapless::Vec<Job<'_>, { bands::MAX_BANDS }> = heapless::Vec::new();
        let it = l
            .data_mut()
            .chunks_mut(n)
            .zip(m.data_mut().chunks_mut(n))
            .zip(s.data_mut().chunks_mut(n))
            .zip(r.data_mut().chunks_mut(n))
            .zip(y.data_mut().chunks_mut(n));
        let mut start = 0;
        for ((((l, m), s), r), y) in it {
            let len = l.len();
            // Cannot fail: rows_per_band makes at most MAX_BANDS bands.
            let _ = jobs.push(Job {
                start,
                out: [l, m, s, r],
                y,
            });
            start += len;
        }
        bands::run(&mut jobs, self.threads, |job| {
            let len = job.y.len();
            let inp = rgbp
                .planes
                .each_ref()
                .map(|p| &p.data()[job.start..job.start + len]);
            transform_rows(&coeffs, inp, job.out.each_mut().map(|s| &mut **s), job.y);
        });
        Ok(())
    }
}

/// One band of [`ColorTransform::apply`]: sample offset and its output slices.
struct Job<'a> {
    start: usize,
    out: [&'a mut [f32]; 4],
    y: &'a mut [f32],
}

/// `out[e][x] = sum_j c[e][j] * inp[j][x]` for L, M, S, R and Y; every slice the same length.
#[inline(always)]
pub(crate) fn transform_rows(c: &Coeffs, inp: [&[f32]; 4], out: [&mut [f32]; 4], y: &mut [f32]) {
    let n = y.len();
    transform_rows_lmsr(c, inp, out, n);
    let [r, g, b, p] = inp.map(|s| &s[..n]);
    let k = c.0[4];
    for x in 0..n {
        y[x] = k[0] * r[x] + k[1] * g[x] + k[2] * b[x] + k[3] * p[x];
    }
}

/// [`transform_rows`] for L, M, S, R only (no Y row), `n` values per slice.
#[inline(always)]
pub(crate) fn transform_rows_lmsr(c: &Coeffs, inp: [&[f32]; 4], out: [&mut [f32]; 4], n: usize) {
    let [r, g, b, p] = inp.map(|s| &s[..n]);
    for (e, o) in out.into_iter().enumerate() {
        let o = &mut o[..n];
        let k = c.0[e];
        for x in 0..n {
            o[x] = k[0] * r[x] + k[1] * g[x] + k[2] * b[x] + k[3] * p[x];
        }
    }
}

fn check_size(name: &'static str, p: &Rgbp<f32>, w: usize, h: usize) -> Result<(), PipelineError> {
    for q in &p.planes {
        if q.width() != w || q.height() != h {
            return Err(size_error(name, q.width(), q.height(), w, h));
        }
    }
    Ok(())
}

pub(crate) fn size_error(
    name: &'static str,
    w: usize,
    h: usize,
    ww: usize,
    wh: usize,
) -> PipelineError {
    PipelineError::geometry(name, format!("{w}x{h}, but the frame is {ww}x{wh}"))
}

#[cfg(test)]
// Tests compare plane by plane and pixel by pixel: indices read clearer than zipped iterators.
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;

    fn planes_from(px: &[[f32; 4]], w: usize, h: usize) -> Rgbp<f32> {
        let mut p = Rgbp::new(w, h);
        for (i, v) in px.iter().enumerate() {
            for c in 0..4 {
                p.planes[c].data_mut()[i] = v[c];
            }
        }
        p
    }

    #[test]
    fn identity_passes_rgbp_through_and_y_weighs_the_first_two() {
        let px = [
            [1.0, 2.0, 3.0, 4.0],
            [0.5, 0.0, 7.0, 1e4],
            [0.0, 0.0, 0.0, 0.0],
        ];
        let rgbp = planes_from(&px, 3, 1);
        let t = ColorTransform::new(Mat4::IDENTITY, 1.0).unwrap();
        let mut lmsr = Rgbp::new(3, 1);
        let mut y = Plane::new(3, 1);
        t.apply(&rgbp, &mut lmsr, &mut y).unwrap();
        for (i, v) in px.iter().enumerate() {
            for c in 0..4 {
                assert_eq!(lmsr.planes[c].data()[i], v[c]);
            }
            let want = 0.689903 * v[0] + 0.348322 * v[1];
            assert!(
                (y.data()[i] - want).abs() <= 1e-6 * want.abs().max(1.0),
                "{i}"
            );
        }
    }

    #[test]
    fn paper_a_on_a_hand_worked_pixel() {
        // RGBP (1, 2, 3, 4), worked by hand from Appendix 2:
        // L = -0.1592 + 2(0.5772) - 3(2.2128) + 4(1.7319) = 1.2844
        // M = -0.5385 + 2(1.7578) - 3(0.9488) + 4(0.6684) = 2.8043
        // S = -1.0384 - 2(1.5815) + 3(0.6083) + 4(1.1282) = 2.1363
        // R =  2.2845 + 2(4.1602) + 3(3.4431) - 4(2.5556) = 10.7118
        // Y = 0.689903 L + 0.348322 M = 1.862911; with scale 2 everything doubles.
        let rgbp = planes_from(&[[1.0, 2.0, 3.0, 4.0]], 1, 1);
        let t = ColorTransform::new(Mat4::PAPER_A, 2.0).unwrap();
        let mut lmsr = Rgbp::new(1, 1);
        let mut y = Plane::new(1, 1);
        t.apply(&rgbp, &mut lmsr, &mut y).unwrap();
        let want = [1.2844f32, 2.8043, 2.1363, 10.7118];
        for c in 0..4 {
            let got = lmsr.planes[c].data()[0];
            assert!((got - 2.0 * want[c]).abs() < 2e-5, "channel {c}: {got}");
        }
        assert!(
            (y.data()[0] - 2.0 * 1.862911).abs() < 2e-5,
            "{}",
            y.data()[0]
        );
        let (px, py) = t.pixel([1.0, 2.0, 3.0, 4.0]);
        assert!((px[3] - 21.4236).abs() < 2e-5 && (py - 3.725822).abs() < 2e-5);
    }

    #[test]
    fn banded_parallel_apply_equals_the_per_pixel_reference() {
        let (w, h) = (37, 29);
        let mut rgbp = Rgbp::new(w, h);
        let mut s = 12345u32;
        for p in &mut rgbp.planes {
            for v in p.data_mut() {
                s = s.wrapping_mul(1664525).wrapping_add(1013904223);
                *v = (s >> 8) as f32 / 65536.0;
            }
        }
        for threads in [1, 2, 5] {
            let t = ColorTransform {
                threads,
                scale: 3.5,
                ..ColorTransform::default()
            };
            let mut lmsr = Rgbp::new(w, h);
            let mut y = Plane::new(w, h);
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(2)
                .build()
                .unwrap();
            pool.install(|| t.apply(&rgbp, &mut lmsr, &mut y)).unwrap();
            for i in 0..w * h {
                let v = std::array::from_fn(|c| rgbp.planes[c].data()[i]);
                let (want, wy) = t.pixel(v);
                // f32 rounding scales with the terms summed (A mixes signs), not the result.
                let size = |row: [f32; 4]| {
                    t.scale * row.iter().zip(v).map(|(a, x)| (a * x).abs()).sum::<f32>() + 1e-6
                };
                for c in 0..4 {
                    let got = lmsr.planes[c].data()[i];
                    let tol = 1e-6 * size(t.a.0[c]);
                    assert!((got - want[c]).abs() <= tol, "{i} {c}: {got} {}", want[c]);
                }
                let tol = 1e-6 * (size(t.a.0[0]) + size(t.a.0[1]));
                assert!((y.data()[i] - wy).abs() <= tol, "{i}");
            }
        }
    }

    #[test]
    fn bad_sizes_scale_and_threads_are_errors() {
        let rgbp = Rgbp::<f32>::new(4, 3);
        let mut lmsr = Rgbp::new(4, 3);
        let mut y = Plane::new(4, 2);
        let t = ColorTransform::default();
        let e = t.apply(&rgbp, &mut lmsr, &mut y).unwrap_err().to_string();
        assert!(e.starts_with("y: 4x2") && e.contains("4x3"), "{e}");
        let mut small = Rgbp::new(3, 3);
        let mut y = Plane::new(4, 3);
        let e = t.apply(&rgbp, &mut small, &mut y).unwrap_err().to_string();
        assert!(e.starts_with("lmsr"), "{e}");
        assert!(ColorTransform::new(Mat4::PAPER_A, 0.0).is_err());
        assert!(ColorTransform::new(Mat4::PAPER_A, f32::NAN).is_err());
        let t = ColorTransform {
            threads: 0,
            ..ColorTransform::default()
        };
        assert!(t.validate().unwrap_err().to_string().contains("threads"));
    }
}
