//! The goal histograms of a whole frame (Eq. 17), counted fast: the "statistics" stage of
//! [`crate::pipeline::Pipeline`].
//!
//! [`GoalHistogram::add`] bins one value at a time; a frame has a million pixels and two
//! classes, and that loop (a log10, a branch and a scattered increment per value) was the
//! largest stage of the frame (15 ms of 46 on one thread, docs/perf.md). [`GoalCounter`]:
//!
//! - samples every [`SAMPLE_STEP`]-th pixel of every [`SAMPLE_STEP`]-th row: the histogram is a
//!   statistic of the frame, and a quarter of a million samples place its densest window as
//!   well as a million do (the error this causes is measured in the tests below and in
//!   docs/perf.md);
//! - computes the bin indices of a sampled row (with `Y = l L + m M` per sample when it
//!   counts from L and M) in one loop compiled for the CPU's vector unit ([`Binner::index`]
//!   is branch-free), then increments the bins in a scalar loop, with the
//!   saturated and the zero pixels counted in two extra bins so that loop has no branch either,
//!   alternating between two copies of each histogram;
//! - splits the frame into row bands, each with its own counts, run on the caller's rayon pool
//!   and summed into the two [`GoalHistogram`]s at the end.
//!
//! Everything is sized in [`GoalCounter::new`]: counting a frame allocates nothing. The scalar
//! reference is [`GoalHistogram::add`] on the same samples; the tests require identical bins.

use crate::color::PhotopicWeights;
use crate::error::PipelineError;
use crate::isa::Isa;
use crate::model::adaptation::{Binner, GoalHistogram};
use crate::planes::{Plane, Rgbp};
use crate::radiance::bands::{self, MAX_BANDS};

/// Every this many pixels and rows are counted. Why 2: a quarter of the pixels is still a
/// quarter of a million samples at 1320x736, so the densest 1.6-decade window of the
/// histogram moves by at most one 0.01-decade bin against the full count on the test scenes
/// (measured below), while the stage costs a quarter; a factor of 4 would start to miss
/// small bright objects of a few pixels that the full count sees.
pub const SAMPLE_STEP: usize = 2;

/// Counts the goal histograms of whole frames (see the module docs).
#[derive(Debug)]
pub struct GoalCounter {
    width: usize,
    height: usize,
    threads: usize,
    isa: Isa,
    rows_per_band: usize,
    /// Per band: two copies of the cones' `bins + 2` counts (see `count_band`), then two of
    /// the rods'.
    counts: Vec<u32>,
    cone_len: usize,
    rod_len: usize,
    /// Per band, the cones' and the rods' bin indices of one sampled row
    /// (`2 * samples_per_row(width)`).
    idx_rows: Vec<u32>,
}

/// The samples of a `width`-pixel row (every `SAMPLE_STEP`-th pixel from the first).
fn samples_per_row(width: usize) -> usize {
    width.div_ceil(SAMPLE_STEP)
}

/// Where the cones' values of a band come from.
#[derive(Clone, Copy)]
enum YBand<'a> {
    /// A luminance plane's rows.
    Plane(&'a [f32]),
    /// `Y = l L + m M` from the L and M planes' rows, computed per sample.
    Lm {
        l: &'a [f32],
        m: &'a [f32],
        weights: PhotopicWeights,
    },
}

/// One band's work: its rows of the three planes, its counts and its index scratch.
struct Job<'a> {
    y: YBand<'a>,
    r: &'a [f32],
    mask: &'a [u8],
    cones: &'a mut [u32],
    rods: &'a mut [u32],
    idx: &'a mut [u32],
}

impl GoalCounter {
    /// A counter for `width x height` frames and the bins of `cones` and `rods`.
    pub fn new(
        width: usize,
        height: usize,
        threads: usize,
        cones: &GoalHistogram,
        rods: &GoalHistogram,
    ) -> Result<GoalCounter, PipelineError> {
        bands::check_threads(threads)?;
        if width == 0 || height == 0 {
            return Err(PipelineError::geometry(
                "frame",
                format!("{width}x{height}; expected a non-empty frame"),
            ));
        }
        // Bands start on a sampled row, so every band samples the same rows a single band
        // would.
        let rows_per_band = bands::rows_per_band(height, threads).next_multiple_of(SAMPLE_STEP);
        let n_bands = height.div_ceil(rows_per_band);
        let (cone_len, rod_len) = (
            cones.binner().zeros as usize + 1,
            rods.binner().zeros as usize + 1,
        );
        Ok(GoalCounter {
            width,
            height,
            threads,
            isa: Isa::detect(),
            rows_per_band,
            counts: vec![0; n_bands * 2 * (cone_len + rod_len)],
            cone_len,
            rod_len,
            idx_rows: vec![0; n_bands * 2 * samples_per_row(width)],
        })
    }

    /// Runs the index loop with `isa` (`Scalar`: the baseline build of the same code).
    pub fn with_isa(mut self, isa: Isa) -> Result<GoalCounter, PipelineError> {
        if !isa.is_supported() {
            return Err(PipelineError::value(
                "isa",
                format!("{} is not supported by this CPU", isa.name()),
            ));
        }
        self.isa = isa;
        Ok(self)
    }

    /// The instruction set of the index loop.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Resets `cones` and `rods` and counts the frame's samples into them: `y` (cd/m^2) for
    /// the cones, `r` (scotopic cd/m^2) for the rods, a pixel with a non-zero `mask` as
    /// saturated in both. Run inside the caller's rayon pool when `threads > 1`.
    pub fn count(
        &mut self,
        y: &Plane<f32>,
        r: &Plane<f32>,
        mask: &Plane<u8>,
        cones: &mut GoalHistogram,
        rods: &mut GoalHistogram,
    ) -> Result<(), PipelineError> {
        self.count_inner(Some(y), None, r, mask, cones, rods)
    }

    /// [`GoalCounter::count`] with the cones' values `Y = l L + m M` computed from `lmsr`'s L
    /// and M planes (model.md section 0), so the merge need not write a Y plane; the rods'
    /// from its R plane.
    pub fn count_lm(
        &mut self,
        lmsr: &Rgbp<f32>,
        weights: PhotopicWeights,
        mask: &Plane<u8>,
        cones: &mut GoalHistogram,
        rods: &mut GoalHistogram,
    ) -> Result<(), PipelineError> {
        let [l, m, _, r] = &lmsr.planes;
        if (l.width(), l.height()) != (m.width(), m.height()) {
            return Err(PipelineError::geometry(
                "lmsr",
                "its L and M planes differ in size",
            ));
        }
        self.count_inner(None, Some((l, m, weights)), r, mask, cones, rods)
    }

    fn count_inner(
        &mut self,
        y: Option<&Plane<f32>>,
        lm: Option<(&Plane<f32>, &Plane<f32>, PhotopicWeights)>,
        r: &Plane<f32>,
        mask: &Plane<u8>,
        cones: &mut GoalHistogram,
        rods: &mut GoalHistogram,
    ) -> Result<(), PipelineError> {
        let (w, h) = (self.width, self.height);
        let yp = match (y, &lm) {
            (Some(y), _) => y,
            (None, Some((l, _, _))) => l,
            (None, None) => {
                return Err(PipelineError::value("luminance", "neither Y nor L and M"));
            }
        };
        for (name, pw, ph) in [
            ("luminance", yp.width(), yp.height()),
            ("scotopic luminance", r.width(), r.height()),
            ("saturation mask", mask.width(), mask.height()),
        ] {
            if (pw, ph) != (w, h) {
                return Err(PipelineError::geometry(
                    name,
                    format!("{pw}x{ph}; the goal counter was made for {w}x{h}"),
                ));
            }
        }
        let (bc, br) = self.zeroed_for(cones, rods)?;
        let band_px = self.rows_per_band * w;
        let mut jobs: heapless::Vec<Job, MAX_BANDS> = heapless::Vec::new();
        for (((((k, rb), mb), counts), idx), _) in (0..)
            .zip(r.data().chunks(band_px))
            .zip(mask.data().chunks(band_px))
            .zip(self.counts.chunks_mut(2 * (self.cone_len + self.rod_len)))
            .zip(self.idx_rows.chunks_mut(2 * samples_per_row(w)))
            .zip(0..MAX_BANDS)
        {
            let (cones, rods) = counts.split_at_mut(2 * self.cone_len);
            let band = k * band_px..(k * band_px + band_px).min(w * h);
            let yb = match (y, &lm) {
                (Some(y), _) => YBand::Plane(&y.data()[band]),
                (None, Some((l, m, weights))) => YBand::Lm {
                    l: &l.data()[band.clone()],
                    m: &m.data()[band],
                    weights: *weights,
                },
                (None, None) => unreachable!("checked above"),
            };
            // Cannot fail: `new` made at most `MAX_BANDS` bands (rows_per_band's cap).
            let _ = jobs.push(Job {
                y: yb,
                r: rb,
                mask: mb,
                cones,
                rods,
                idx,
            });
        }
        let isa = self.isa;
        bands::run(&mut jobs, self.threads, |job| {
            count_band(isa, w, job, bc, br);
        });
        drop(jobs);
        self.finish(cones, rods)
    }
}

/// One band's counts, lent to the pipeline's fused pass ([`GoalCounter::bands`]), which
/// counts each row as it produces it (while the row is in L1) instead of reading the frame's
/// planes again.
pub(crate) struct CountBand<'a> {
    cones: &'a mut [u32],
    rods: &'a mut [u32],
    idx: &'a mut [u32],
    bc: Binner,
    br: Binner,
    isa: Isa,
}

impl CountBand<'_> {
    /// Counts row `y` of the frame from its L, M, R and mask rows (`Y = l L + m M`); rows off
    /// the sampling grid (`y % SAMPLE_STEP != 0`) count nothing, as in [`GoalCounter::count_lm`].
    // Not inlined: one call per row, and `tools/bench/callgrind.sh` attributes the fused
    // pass's instructions to its parts by these functions.
    #[inline(never)]
    pub(crate) fn row(
        &mut self,
        y: usize,
        l: &[f32],
        m: &[f32],
        weights: PhotopicWeights,
        r: &[f32],
        mask: &[u8],
    ) {
        if !y.is_multiple_of(SAMPLE_STEP) {
            return;
        }
        count_row(
            self.isa,
            YBand::Lm { l, m, weights },
            r,
            mask,
            self.bc,
            self.br,
            self.cones,
            self.rods,
            self.idx,
        );
    }
}

impl GoalCounter {
    /// The binners of `cones` and `rods`, checked against the bins the counter was made for,
    /// with every count zeroed for a new frame.
    fn zeroed_for(
        &mut self,
        cones: &GoalHistogram,
        rods: &GoalHistogram,
    ) -> Result<(Binner, Binner), PipelineError> {
        let (bc, br) = (cones.binner(), rods.binner());
        if bc.zeros as usize + 1 != self.cone_len || br.zeros as usize + 1 != self.rod_len {
            return Err(PipelineError::value(
                "goal histogram",
                "its bins changed since the goal counter was made",
            ));
        }
        self.counts.iter_mut().for_each(|c| *c = 0);
        Ok((bc, br))
    }

    /// Rows per band of [`GoalCounter::bands`] (a multiple of the sampling step).
    pub(crate) fn rows_per_band(&self) -> usize {
        self.rows_per_band
    }

    /// Zeroes the counts and lends one [`CountBand`] per band of
    /// [`GoalCounter::rows_per_band`] rows, for the bins of `cones` and `rods`; then
    /// [`GoalCounter::finish`] sums them.
    pub(crate) fn bands(
        &mut self,
        cones: &GoalHistogram,
        rods: &GoalHistogram,
    ) -> Result<heapless::Vec<CountBand<'_>, MAX_BANDS>, PipelineError> {
        let (bc, br) = self.zeroed_for(cones, rods)?;
        let isa = self.isa;
        let mut out = heapless::Vec::new();
        for (counts, idx) in self
            .counts
            .chunks_mut(2 * (self.cone_len + self.rod_len))
            .zip(self.idx_rows.chunks_mut(2 * samples_per_row(self.width)))
        {
            let (cones, rods) = counts.split_at_mut(2 * self.cone_len);
            // Cannot fail: `new` made at most `MAX_BANDS` bands.
            let _ = out.push(CountBand {
                cones,
                rods,
                idx,
                bc,
                br,
                isa,
            });
        }
        Ok(out)
    }

    /// Resets `cones` and `rods` to the counts of the bands lent by [`GoalCounter::bands`].
    ///
    /// The bands' counts are first summed into the first band's (plain `u32` adds over whole
    /// arrays, which vectorise; no count can overflow: a frame has fewer than 2^32 samples),
    /// and each histogram takes one array: adding every band's two copies to the histograms
    /// one by one had cost 100 us a frame at two threads (8 bands, 1320x736), 22 us at one.
    pub(crate) fn finish(
        &mut self,
        cones: &mut GoalHistogram,
        rods: &mut GoalHistogram,
    ) -> Result<(), PipelineError> {
        cones.reset();
        rods.reset();
        let stride = 2 * (self.cone_len + self.rod_len);
        let (first, rest) = self.counts.split_at_mut(stride);
        for band in rest.chunks_exact(stride) {
            add_into(first, band);
        }
        let (c, r) = first.split_at_mut(2 * self.cone_len);
        let (c0, c1) = c.split_at_mut(self.cone_len);
        add_into(c0, c1);
        let (r0, r1) = r.split_at_mut(self.rod_len);
        add_into(r0, r1);
        cones.add_counts(c0)?;
        rods.add_counts(r0)
    }
}

/// `dst[i] += src[i]` over the shorter of the two.
fn add_into(dst: &mut [u32], src: &[u32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d += s;
    }
}

/// Counts the sampled pixels of one band (its first row is a sampled row).
fn count_band(isa: Isa, width: usize, job: &mut Job, bc: Binner, br: Binner) {
    let row_step = SAMPLE_STEP * width;
    let mut start = 0;
    while start < job.r.len() {
        let row = start..start + width;
        let y = match job.y {
            YBand::Plane(y) => YBand::Plane(&y[row.clone()]),
            YBand::Lm { l, m, weights } => YBand::Lm {
                l: &l[row.clone()],
                m: &m[row.clone()],
                weights,
            },
        };
        let (r, m) = (&job.r[row.clone()], &job.mask[row]);
        count_row(isa, y, r, m, bc, br, job.cones, job.rods, job.idx);
        start += row_step;
    }
}

/// Counts the samples of one sampled row (`y`, `r`, `mask` of one row): every
/// `SAMPLE_STEP`-th pixel from the first. `idx` is scratch for the row's indices (at least
/// `2 * samples_per_row(width)`); `cones` and `rods` are two copies each of the classes'
/// `zeros + 1` counts.
#[allow(clippy::too_many_arguments)]
fn count_row(
    isa: Isa,
    y: YBand<'_>,
    r: &[f32],
    m: &[u8],
    bc: Binner,
    br: Binner,
    cones: &mut [u32],
    rods: &mut [u32],
    idx: &mut [u32],
) {
    let n = samples_per_row(r.len());
    let (ic, ir) = idx[..2 * n].split_at_mut(n);
    // The whole row's indices in one vector loop (one loop setup and one scalar tail per row;
    // runs of 64 samples had paid both per run, and the tail was 8 of every 64 samples).
    indices(isa, y, r, m, bc, br, ic, ir);
    // Two copies of each histogram, even samples into the first, odd into the second:
    // neighbouring samples often fall into the same bin, and two increments of one counter in
    // a row wait for each other's store; alternating copies halves that.
    let (c0, c1) = cones.split_at_mut(cones.len() / 2);
    let (r0, r1) = rods.split_at_mut(rods.len() / 2);
    assert!(
        c0.len() == bc.zeros as usize + 1
            && c1.len() == c0.len()
            && r0.len() == br.zeros as usize + 1
            && r1.len() == r0.len()
    );
    let bump = |h: &mut [u32], i: u32| {
        debug_assert!((i as usize) < h.len());
        // SAFETY: `indices` clamps every index to at most the binner's `zeros`, and each copy
        // holds `zeros + 1` counts (asserted above). Unchecked: the four bounds checks per
        // pair of samples were half of this loop's instructions.
        unsafe { *h.get_unchecked_mut(i as usize) += 1 };
    };
    // Four samples of each class an iteration: the loop's own three instructions were a
    // quarter of the loop at two (docs/perf.md).
    let (qc, qr) = (ic.chunks_exact(4), ir.chunks_exact(4));
    let (tc, tr) = (qc.remainder(), qr.remainder());
    for (c, r) in qc.zip(qr) {
        bump(c0, c[0]);
        bump(c1, c[1]);
        bump(r0, r[0]);
        bump(r1, r[1]);
        bump(c0, c[2]);
        bump(c1, c[3]);
        bump(r0, r[2]);
        bump(r1, r[3]);
    }
    // The last 0-3 samples, even ones into the first copy, odd ones into the second.
    for (k, (&c, &r)) in tc.iter().zip(tr).enumerate() {
        if k % 2 == 0 {
            bump(c0, c);
            bump(r0, r);
        } else {
            bump(c1, c);
            bump(r1, r);
        }
    }
}

/// The bin indices of the samples of one row (every `SAMPLE_STEP`-th value), each clamped to
/// its binner's `zeros` (which [`Binner::index`] never exceeds; the clamp makes the unchecked
/// increments of `count_row` safe whatever the float arithmetic does). Compiled for `isa`.
#[allow(clippy::too_many_arguments)]
fn indices(
    isa: Isa,
    y: YBand<'_>,
    r: &[f32],
    m: &[u8],
    bc: Binner,
    br: Binner,
    ic: &mut [u32],
    ir: &mut [u32],
) {
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn body(
        y: YBand<'_>,
        r: &[f32],
        m: &[u8],
        bc: Binner,
        br: Binner,
        ic: &mut [u32],
        ir: &mut [u32],
    ) {
        let (zc, zr) = (bc.zeros, br.zeros);
        let n = ic.len().min(ir.len());
        // The samples of the row's pixel pairs, in plain indexed loops over slices of exactly
        // `SAMPLE_STEP * pairs` values: no bounds check is left, so they vectorise (the stride-2
        // loads become loads and shuffles). An odd last pixel is one more sample.
        let pairs = (r.len().min(m.len()) / SAMPLE_STEP).min(n);
        let w = SAMPLE_STEP * pairs;
        let odd = n > pairs && r.len().min(m.len()) > w;
        let (rr, mk) = (&r[..w], &m[..w]);
        let (icp, irp) = (&mut ic[..pairs], &mut ir[..pairs]);
        match y {
            YBand::Plane(y) => {
                let yy = &y[..w];
                for k in 0..pairs {
                    let x = k * SAMPLE_STEP;
                    let sat = mk[x] != 0;
                    icp[k] = bc.index(yy[x], sat).min(zc);
                    irp[k] = br.index(rr[x], sat).min(zr);
                }
                if odd {
                    let sat = m[w] != 0;
                    ic[pairs] = bc.index(y[w], sat).min(zc);
                    ir[pairs] = br.index(r[w], sat).min(zr);
                }
            }
            YBand::Lm { l, m: mm, weights } => {
                let (ll, mmm) = (&l[..w], &mm[..w]);
                for k in 0..pairs {
                    let x = k * SAMPLE_STEP;
                    // The same expression as a Y plane's (`Y = l L + m M`, no fused
                    // multiply-add), so the same bits.
                    let yv = weights.l * ll[x] + weights.m * mmm[x];
                    let sat = mk[x] != 0;
                    icp[k] = bc.index(yv, sat).min(zc);
                    irp[k] = br.index(rr[x], sat).min(zr);
                }
                if odd {
                    let sat = m[w] != 0;
                    let yv = weights.l * l[w] + weights.m * mm[w];
                    ic[pairs] = bc.index(yv, sat).min(zc);
                    ir[pairs] = br.index(r[w], sat).min(zr);
                }
            }
        }
    }

    /// `body` compiled with one target feature.
    macro_rules! compiled_for {
        ($name:ident, $arch:literal, $feature:literal) => {
            #[cfg(target_arch = $arch)]
            #[target_feature(enable = $feature)]
            #[allow(clippy::too_many_arguments)]
            unsafe fn $name(
                y: YBand<'_>,
                r: &[f32],
                m: &[u8],
                bc: Binner,
                br: Binner,
                ic: &mut [u32],
                ir: &mut [u32],
            ) {
                body(y, r, m, bc, br, ic, ir)
            }
        };
    }
    compiled_for!(avx2, "x86_64", "avx2");
    compiled_for!(sse41, "x86_64", "sse4.1");
    compiled_for!(neon, "aarch64", "neon");

    // No 512-bit copy: AVX-512 CPUs run the AVX2 one.
    let isa = isa.without_avx512();
    match isa {
        // SAFETY: each arm first checks that the CPU has the feature (a cached atomic load);
        // the body is safe Rust: the feature changes only code generation.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 if isa.is_supported() => unsafe { avx2(y, r, m, bc, br, ic, ir) },
        #[cfg(target_arch = "x86_64")]
        Isa::Sse41 if isa.is_supported() => unsafe { sse41(y, r, m, bc, br, ic, ir) },
        #[cfg(target_arch = "aarch64")]
        Isa::Neon => unsafe { neon(y, r, m, bc, br, ic, ir) },
        _ => body(y, r, m, bc, br, ic, ir),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::adaptation::{AdaptationParams, Class};

    /// xorshift64*: deterministic test data without a dependency.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
        }
        fn unit(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    fn histograms() -> (GoalHistogram, GoalHistogram) {
        let p = AdaptationParams::default();
        (
            GoalHistogram::new(&p, Class::Cones).unwrap(),
            GoalHistogram::new(&p, Class::Rods).unwrap(),
        )
    }

    /// A frame of log-uniform values over 1e-9..1e9 with every special value sprinkled in.
    fn frame(w: usize, h: usize, seed: u64) -> (Plane<f32>, Plane<f32>, Plane<u8>) {
        let mut rng = Rng(seed);
        let special = [
            0.0f32,
            -1.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e-40,
            f32::MAX,
            f32::MIN_POSITIVE,
        ];
        let value = |rng: &mut Rng| -> f32 {
            if rng.next().is_multiple_of(16) {
                special[(rng.next() % special.len() as u64) as usize]
            } else {
                10f64.powf(rng.unit() * 18.0 - 9.0) as f32
            }
        };
        let mut y = Plane::new(w, h);
        let mut r = Plane::new(w, h);
        let mut m = Plane::new(w, h);
        for i in 0..w * h {
            y.data_mut()[i] = value(&mut rng);
            r.data_mut()[i] = value(&mut rng);
            m.data_mut()[i] = u8::from(rng.next().is_multiple_of(20));
        }
        (y, r, m)
    }

    /// The reference: `GoalHistogram::add` on exactly the sampled pixels.
    fn reference(y: &Plane<f32>, r: &Plane<f32>, m: &Plane<u8>) -> (GoalHistogram, GoalHistogram) {
        let (mut c, mut rd) = histograms();
        for row in (0..y.height()).step_by(SAMPLE_STEP) {
            for x in (0..y.width()).step_by(SAMPLE_STEP) {
                if m.row(row)[x] != 0 {
                    c.add_saturated();
                    rd.add_saturated();
                } else {
                    c.add(y.row(row)[x]);
                    rd.add(r.row(row)[x]);
                }
            }
        }
        (c, rd)
    }

    fn same(a: &GoalHistogram, b: &GoalHistogram) {
        assert_eq!(a.counted(), b.counted());
        assert_eq!(a.zeros(), b.zeros());
        assert_eq!(a.saturated(), b.saturated());
        assert_eq!(a.goal(), b.goal());
    }

    #[test]
    fn every_isa_and_thread_count_gives_the_reference_bins() {
        // Widths that leave short runs, odd columns and 0-3 samples after the increment loop's
        // fours; heights that leave short bands.
        for (w, h, seed) in [
            (300usize, 37usize, 1u64),
            (128, 64, 2),
            (7, 5, 3),
            (1, 1, 4),
            // 7 samples a row: the increments' last 3 after the loop of 4.
            (13, 9, 5),
        ] {
            let (y, r, m) = frame(w, h, seed);
            let (rc, rr) = reference(&y, &r, &m);
            for isa in Isa::all_supported() {
                for threads in [1usize, 2, 3] {
                    let (mut c, mut rd) = histograms();
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    let mut k = GoalCounter::new(w, h, threads, &c, &rd)
                        .unwrap()
                        .with_isa(isa)
                        .unwrap();
                    pool.install(|| k.count(&y, &r, &m, &mut c, &mut rd))
                        .unwrap();
                    same(&c, &rc);
                    same(&rd, &rr);
                    // The bins themselves: a goal computed from a histogram with one more
                    // pixel in any bin would differ somewhere; compare through a second
                    // count into the same histograms (count resets them first).
                    pool.install(|| k.count(&y, &r, &m, &mut c, &mut rd))
                        .unwrap();
                    same(&c, &rc);
                }
            }
        }
    }

    #[test]
    fn y_from_l_and_m_counts_what_a_y_plane_does() {
        // An odd width: the last sample is a pixel without a pair.
        let (w, h) = (301usize, 37usize);
        let (l, m, mask) = frame(w, h, 11);
        let (r, _, _) = frame(w, h, 12);
        let weights = PhotopicWeights::default();
        let mut y = Plane::new(w, h);
        for i in 0..w * h {
            y.data_mut()[i] = weights.l * l.data()[i] + weights.m * m.data()[i];
        }
        let mut lmsr = Rgbp::new(w, h);
        lmsr.planes[0] = l;
        lmsr.planes[1] = m;
        lmsr.planes[3] = r.clone();
        for (isa, threads) in Isa::all_supported().flat_map(|i| [(i, 1usize), (i, 2)]) {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let (mut c, mut rd) = histograms();
            let (mut c2, mut rd2) = histograms();
            let mut k = GoalCounter::new(w, h, threads, &c, &rd)
                .unwrap()
                .with_isa(isa)
                .unwrap();
            pool.install(|| k.count(&y, &r, &mask, &mut c, &mut rd))
                .unwrap();
            pool.install(|| k.count_lm(&lmsr, weights, &mask, &mut c2, &mut rd2))
                .unwrap();
            same(&c, &c2);
            same(&rd, &rd2);
        }
    }

    /// `Binner::index` on integer bit classes against its earlier f32-compare form: every
    /// special value, every value next to a class boundary and random bit patterns (all
    /// signs, NaN payloads, subnormals), both classes, with and without the mask.
    #[test]
    fn the_bit_classes_give_the_f32_compares_bins() {
        let (c, r) = histograms();
        let mut rng = Rng(21);
        let edges = [
            0u32,
            1,
            0x007f_ffff,
            0x0080_0000,
            0x0080_0001,
            0x3f80_0000,
            0x7f7f_ffff,
            0x7f80_0000,
            0x7f80_0001,
            0x7fc0_0000,
            0x7fff_ffff,
            0x8000_0000,
            0x8000_0001,
            0xff80_0000,
            0xffc0_0000,
            0xffff_ffff,
        ];
        let values = edges
            .into_iter()
            .chain((0..2_000_000).map(|_| (rng.next() >> 32) as u32));
        for bits in values {
            let v = f32::from_bits(bits);
            for b in [c.binner(), r.binner()] {
                for sat in [false, true] {
                    assert_eq!(
                        b.index(v, sat),
                        b.index_f32_selects(v, sat),
                        "{bits:#010x} sat {sat}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_special_values_land_where_add_puts_them() {
        let (c, _) = histograms();
        let b = c.binner();
        assert_eq!(b.index(0.0, false), b.zeros);
        assert_eq!(b.index(-3.0, false), b.zeros);
        assert_eq!(b.index(f32::NAN, false), b.zeros);
        assert_eq!(b.index(f32::NEG_INFINITY, false), b.zeros);
        assert_eq!(b.index(f32::INFINITY, false), b.saturated);
        assert_eq!(b.index(1.0, true), b.saturated);
        assert_eq!(b.index(1e-40, false), 0);
        assert_eq!(b.index(f32::MAX, false), b.saturated - 1);
    }

    /// The sampling's error on textured scenes: smooth gradients over up to six decades with
    /// a checkerboard of a second level and noise. Where the histogram is nearly flat (a
    /// gradient), its densest window is ill-defined: windows decades apart hold almost the
    /// same number of pixels, and any noise (sampling, or the camera's own) moves the goal far.
    /// So the error measured is what the goal is for: the window `[goal, goal rho]` chosen
    /// from the samples must hold, in the full frame, at least 98% of the pixels the best
    /// full-frame window holds. The worst shift in decades is printed for docs/perf.md.
    #[test]
    fn the_sampled_goal_holds_as_many_pixels_as_the_full_count() {
        let (w, h) = (320usize, 184usize);
        let rho = AdaptationParams::default().rho;
        let mut rng = Rng(9);
        let mut worst: (f64, f64) = (1.0, 0.0);
        for scene in 0..40 {
            let mut y = Plane::new(w, h);
            let mut r = Plane::new(w, h);
            let m = Plane::new(w, h);
            let (a, span) = (rng.unit() * 8.0 - 5.0, rng.unit() * 6.0);
            for yy in 0..h {
                for x in 0..w {
                    let t = (x as f64 / w as f64 + yy as f64 / h as f64) * 0.5;
                    let check = if (x / 3 + yy / 3) % 2 == 0 { 0.0 } else { 0.7 };
                    let noise = rng.unit() * 0.2;
                    let v = 10f64.powf(a + span * t + check + noise) as f32;
                    y.data_mut()[yy * w + x] = v;
                    r.data_mut()[yy * w + x] = 2.0 * v;
                }
            }
            let (mut c, mut rd) = histograms();
            let mut k = GoalCounter::new(w, h, 1, &c, &rd).unwrap();
            k.count(&y, &r, &m, &mut c, &mut rd).unwrap();
            let (mut fc, mut fr) = histograms();
            fc.add_slice(y.data());
            fr.add_slice(r.data());
            for (plane, s, f) in [(&y, c.goal(), fc.goal()), (&r, rd.goal(), fr.goal())] {
                let held = |g: f64| {
                    plane
                        .data()
                        .iter()
                        .filter(|&&v| f64::from(v) >= g && f64::from(v) < g * rho)
                        .count() as f64
                };
                let (hs, hf) = (held(s), held(f));
                let ratio = if hf > 0.0 { hs / hf } else { 1.0 };
                let shift = (s / f).log10().abs();
                worst = (worst.0.min(ratio), worst.1.max(shift));
                assert!(
                    ratio >= 0.98,
                    "scene {scene}: sampled goal {s} holds {hs} pixels, full goal {f} {hf}"
                );
            }
        }
        eprintln!(
            "sampled goal: least held/best {:.4}, largest shift {:.3} decades",
            worst.0, worst.1
        );
    }

    #[test]
    fn planes_of_another_size_are_errors() {
        let (mut c, mut rd) = histograms();
        let mut k = GoalCounter::new(8, 8, 1, &c, &rd).unwrap();
        let (y, r, m) = frame(8, 4, 5);
        assert!(k.count(&y, &r, &m, &mut c, &mut rd).is_err());
        assert!(GoalCounter::new(0, 8, 1, &c, &rd).is_err());
        assert!(GoalCounter::new(8, 8, 0, &c, &rd).is_err());
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use crate::model::adaptation::{AdaptationParams, Class};

    /// `cargo test --release -p mesopic-pipeline --lib goal_stats::speed -- --ignored --nocapture`:
    /// least and median wall time of 60 counts of a 1320x736 frame, per ISA, 1 thread.
    #[test]
    #[ignore = "a measurement, not a check"]
    fn speed_on_a_1320x736_frame() {
        let (w, h) = (1320usize, 736usize);
        let p = AdaptationParams::default();
        let mut c = GoalHistogram::new(&p, Class::Cones).unwrap();
        let mut r = GoalHistogram::new(&p, Class::Rods).unwrap();
        let mut y = Plane::new(w, h);
        let mut rp = Plane::new(w, h);
        let m = Plane::new(w, h);
        for (i, v) in y.data_mut().iter_mut().enumerate() {
            *v = 10f32.powf((i % 977) as f32 * 0.004 - 2.0);
        }
        for (i, v) in rp.data_mut().iter_mut().enumerate() {
            *v = 10f32.powf((i % 499) as f32 * 0.006 - 3.0);
        }
        for isa in Isa::all_supported() {
            let mut k = GoalCounter::new(w, h, 1, &c, &r)
                .unwrap()
                .with_isa(isa)
                .unwrap();
            let mut t: Vec<f64> = (0..60)
                .map(|_| {
                    let t0 = std::time::Instant::now();
                    k.count(&y, &rp, &m, &mut c, &mut r).unwrap();
                    t0.elapsed().as_secs_f64() * 1e3
                })
                .collect();
            t.sort_by(f64::total_cmp);
            eprintln!(
                "{}: least {:.3} ms, median {:.3} ms",
                isa.name(),
                t[0],
                t[30]
            );
        }
    }
}
