//! The HDR merge (paper 3.3, model.md section 2): the exposures of an [`ExposureWindow`] become
//! one radiance map, per pixel and channel
//!
//! ```text
//! E = sum_k w(z_k) * lin(z_k)  /  sum_k w(z_k) * t_k * g_k
//! ```
//!
//! with `z_k` the DN (black subtracted) in exposure `k`, `t_k` its exposure time, `g_k` its
//! analogue gain, `lin` the channel's [`Response`] and `w` the triangle [`hat_weight`] (0 at black
//! and at saturation). That is the hat-weighted average of the per-frame estimates
//! `lin(z_k) / (t_k g_k)` with weights `w(z_k) t_k g_k`: under shot noise an estimate's variance
//! falls as its exposure grows, so longer exposures count more. With the hat weight alone (as
//! first written), a short exposure's noisy near-black samples, divided by a tiny exposure,
//! counted as much as the long exposure's clean ones and sprinkled dark areas with coloured
//! speckle. A sample well exposed in only one frame still gets exactly that frame's value.
//!
//! When every weight of a channel is 0 (no exposure measured it):
//! - some exposure saturated it: the value is the tightest lower bound the data gives,
//!   `lin(max_dn) / (t * g)` of the shortest saturated exposure, and the channel's bit
//!   ([`saturation_bit`]) is set in the mask (bit `c` = channel `c` of R, G, B, P; a pixel with
//!   any bit set is "saturated" for the end of the pipeline, which renders it white). That is a
//!   channel saturated in every exposure, or (only when the bracket has gaps wider than the
//!   sensor's range) black in the short ones and saturated in the long ones;
//! - otherwise it was black in every exposure: the value is 0 and no bit is set.
//!
//! Speed: every frame's `1 / (t * g)` and saturation bound is computed once per merge. The
//! inner loop runs over a chunk of a row (`CHUNK` pixels), all exposures of a pixel at once
//! for windows of 1-4 (sums in registers), with no branches (selects only), so it
//! auto-vectorises; the weights are integers in f32 (exact), so `den == 0` exactly marks "no
//! usable sample". A LUT channel gathers `lin(z)` in a separate loop first. The rare flagged
//! pixels get their bound in a scalar pass, and only chunks with a flag narrow the flags into
//! the mask. The same source is compiled for the baseline target ([`Isa::Scalar`], the
//! reference) and with SSE4.1 / AVX2 enabled, selected by the merger's [`Isa`]; without
//! `mul_add` they give the same bits. Row bands run in parallel (see `bands`).
//! [`HdrMerger::merge_lmsr`] fuses the merge with the RGBP -> LMSR matrix per chunk, so the
//! RGBP radiance never goes to memory.
//!
//! The common case of the fused pass (every channel linear, 1-4 exposures, the matrix wanted)
//! has its own AVX2 row kernel, `all_channels`: the four channels and the matrix of 8 pixels in
//! registers, sums and matrix steps as FMAs. Its L, M, S, R, Y differ from the scalar
//! reference's by at most `1e-6 sum_i |k_i m_i|` (measured: 0.24 of that), its mask not at all
//! (`radiance/tests.rs`); 25.4 -> 21.4 instructions per pixel (docs/perf.md).

use crate::cfa::Channel;
use crate::color::{self, transform_rows, transform_rows_lmsr, Coeffs, ColorTransform};
use crate::error::PipelineError;
use crate::isa::Isa;
use crate::planes::{Plane, Rgbp};
use crate::radiance::bands;
use crate::radiance::response::{hat_weight, Linearisation, Response};
use crate::radiance::window::{ExposureWindow, MAX_EXPOSURES};

#[cfg(target_arch = "x86_64")]
mod all_channels;
#[cfg(target_arch = "x86_64")]
mod all_channels_avx512;

/// Pixels per inner-loop chunk. Why 768: each chunk pays about 1000 instructions of slicing
/// and dispatch for its 4 channels, which at 256 pixels had cost 4 instructions per pixel
/// (docs/perf.md; 1320-pixel rows now take 2 chunks instead of 6), while the merged channels
/// and flags of a chunk (24 KiB; 36 KiB with LUT channels' gathered values) stay in L1 (48
/// KiB per core here) or at worst L2 next to the input rows.
const CHUNK: usize = 768;

/// Pixels per block of the AVX2 all-channel merge ([`all_channels`]): one vector of f32.
#[cfg(target_arch = "x86_64")]
const LANES: usize = 8;

/// The mask bit of channel `c` (R = 1, G = 2, B = 4, P = 8): set when no exposure measured that
/// channel and at least one saturated it.
pub const fn saturation_bit(c: Channel) -> u8 {
    1 << (c as u8)
}

/// What one merge saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MergeReport {
    /// Exposures merged (the window's length).
    pub exposures: usize,
    /// Pixels with at least one saturation bit set.
    pub saturated_pixels: usize,
}

/// Merges exposure windows into radiance maps. Holds no per-frame buffers: every per-frame
/// quantity lives on the stack, so [`HdrMerger::merge`] allocates nothing (with `threads == 1`
/// it does not call rayon at all).
#[derive(Debug, Clone)]
pub struct HdrMerger {
    threads: usize,
    isa: Isa,
}

/// One exposure as the kernels see it.
#[derive(Clone, Copy)]
struct FrameIn<'a> {
    planes: &'a Rgbp<u16>,
    /// `exposure_s * analogue_gain`: the weight factor of this frame's samples.
    te: f32,
    /// Per channel, `lin(max_dn) * inv`: the lower bound a saturated sample gives.
    sat: [f32; 4],
}

/// How a kernel linearises one channel.
#[derive(Clone, Copy)]
enum ChannelLin<'a> {
    Linear,
    /// Exactly `max_dn + 1` entries.
    Lut(&'a [f32]),
}

/// Everything a band needs to read.
struct Inputs<'a> {
    frames: heapless::Vec<FrameIn<'a>, MAX_EXPOSURES>,
    lins: [ChannelLin<'a>; 4],
    max_dn: u16,
    /// The least `te` of the window: every non-zero `den` is at least this (see
    /// [`Kernel::finish`]).
    te_min: f32,
    width: usize,
    coeffs: Option<Coeffs>,
    /// Every exposure's samples are at most `max_dn` (the window's bounds): the all-channel
    /// kernels skip their per-sample clamp (x86_64 only: elsewhere the portable kernel clamps).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    capped: bool,
}

/// The merge's chunk buffers: the merged channels, the saturation bits of each channel (in
/// 32-bit lanes, as wide as the f32 compares that set them: u8 flags cost a pack per channel
/// and vector; one array per channel, so each channel stores its bits without reading and
/// nothing needs clearing; combined into the mask only in chunks that have one) and a LUT
/// channel's gathered values. 36 KiB: a band of the two-pass merge keeps one on its stack;
/// the fused pass lends one per band ([`MergeScratch::boxed`]), so a row does not zero 36 KiB
/// each time.
pub(crate) struct MergeScratch {
    merged: [[f32; CHUNK]; 4],
    flags: [[u32; CHUNK]; 4],
    lins: [[f32; CHUNK]; 4],
}

impl MergeScratch {
    fn zeroed() -> MergeScratch {
        MergeScratch {
            merged: [[0.0; CHUNK]; 4],
            flags: [[0; CHUNK]; 4],
            lins: [[0.0; CHUNK]; 4],
        }
    }

    /// A scratch on the heap (made once, with the fused pass's row buffers).
    pub(crate) fn boxed() -> Box<MergeScratch> {
        Box::new(MergeScratch::zeroed())
    }
}

impl std::fmt::Debug for MergeScratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("MergeScratch")
    }
}

/// One row band: its first row and its rows of every output.
struct Job<'a> {
    y0: usize,
    out: [&'a mut [f32]; 4],
    lum: Option<&'a mut [f32]>,
    mask: &'a mut [u8],
    saturated: usize,
}

impl HdrMerger {
    /// A merger that cuts frames into row bands for `threads` threads (1 = serial, no rayon).
    /// With more, the bands run in the caller's rayon pool: call the merge inside
    /// `pool.install(..)` to choose the pool (else rayon's global pool runs it).
    pub fn new(threads: usize) -> Result<Self, PipelineError> {
        bands::check_threads(threads)?;
        Ok(HdrMerger {
            threads,
            isa: Isa::detect(),
        })
    }

    /// The same merger running its kernels with `isa` ([`Isa::Scalar`] is the reference build;
    /// every other set gives the same bits). An instruction set this CPU lacks is an error.
    pub fn with_isa(self, isa: Isa) -> Result<Self, PipelineError> {
        if !isa.is_supported() {
            return Err(PipelineError::value(
                "isa",
                format!("instruction set {isa} is not supported by this CPU"),
            ));
        }
        Ok(HdrMerger { isa, ..self })
    }

    /// The instruction set the kernels run with.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// The thread setting.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Merges the window's exposures into `out` (relative radiance R, G, B, P: linearised DN per
    /// second at unit gain) and writes the saturation mask. `out` and `mask` must have the
    /// window's size; the window must hold at least one exposure (while it fills, the merge
    /// uses what it has).
    pub fn merge(
        &self,
        window: &ExposureWindow,
        response: &Response,
        out: &mut Rgbp<f32>,
        mask: &mut Plane<u8>,
    ) -> Result<MergeReport, PipelineError> {
        for p in &out.planes {
            check_plane("out", p.width(), p.height(), window)?;
        }
        let inputs = prepare(window, response, None)?;
        let [r, g, b, p] = &mut out.planes;
        self.run(
            [r.data_mut(), g.data_mut(), b.data_mut(), p.data_mut()],
            None,
            mask,
            &inputs,
        )
    }

    /// The merge fused with RGBP -> LMSR: writes `lmsr` (L, M, S, R in absolute units) and the
    /// photopic luminance `y` straight from the exposures, in one pass, with the same mask and
    /// values as [`HdrMerger::merge`] followed by [`ColorTransform::apply`] (up to f32
    /// rounding). `transform.threads` is ignored: this merger's setting applies.
    pub fn merge_lmsr(
        &self,
        window: &ExposureWindow,
        response: &Response,
        transform: &ColorTransform,
        lmsr: &mut Rgbp<f32>,
        y: &mut Plane<f32>,
        mask: &mut Plane<u8>,
    ) -> Result<MergeReport, PipelineError> {
        self.merge_lmsr_inner(window, response, transform, lmsr, Some(y), mask)
    }

    /// [`HdrMerger::merge_lmsr`] without the Y plane: for consumers that compute
    /// `Y = l L + m M` themselves (the pipeline's goal counter and renderer), which saves
    /// writing and reading a frame-sized f32 plane.
    pub fn merge_lmsr_without_y(
        &self,
        window: &ExposureWindow,
        response: &Response,
        transform: &ColorTransform,
        lmsr: &mut Rgbp<f32>,
        mask: &mut Plane<u8>,
    ) -> Result<MergeReport, PipelineError> {
        self.merge_lmsr_inner(window, response, transform, lmsr, None, mask)
    }

    fn merge_lmsr_inner(
        &self,
        window: &ExposureWindow,
        response: &Response,
        transform: &ColorTransform,
        lmsr: &mut Rgbp<f32>,
        y: Option<&mut Plane<f32>>,
        mask: &mut Plane<u8>,
    ) -> Result<MergeReport, PipelineError> {
        ColorTransform {
            threads: 1,
            ..*transform
        }
        .validate()?;
        for p in &lmsr.planes {
            check_plane("lmsr", p.width(), p.height(), window)?;
        }
        if let Some(y) = &y {
            check_plane("y", y.width(), y.height(), window)?;
        }
        let inputs = prepare(window, response, Some(transform.coeffs()))?;
        let [l, m, s, r] = &mut lmsr.planes;
        let out = [l.data_mut(), m.data_mut(), s.data_mut(), r.data_mut()];
        self.run(out, y.map(|y| y.data_mut()), mask, &inputs)
    }

    fn run(
        &self,
        out: [&mut [f32]; 4],
        lum: Option<&mut [f32]>,
        mask: &mut Plane<u8>,
        inputs: &Inputs<'_>,
    ) -> Result<MergeReport, PipelineError> {
        let w = inputs.width;
        let h = inputs.frames[0].planes.height();
        check_plane_size("mask", mask.width(), mask.height(), w, h)?;
        let rows = bands::rows_per_band(h, self.threads);
        let n = rows * w;
        let mut jobs: heapless::Vec<Job<'_>, { bands::MAX_BANDS }> = heapless::Vec::new();
        let [o0, o1, o2, o3] = out;
        let mut lum_chunks = lum.map(|l| l.chunks_mut(n));
        let it = o0
            .chunks_mut(n)
            .zip(o1.chunks_mut(n))
            .zip(o2.chunks_mut(n))
            .zip(o3.chunks_mut(n))
            .zip(mask.data_mut().chunks_mut(n));
        for (i, ((((a, b), c), d), m)) in it.enumerate() {
            let lum = lum_chunks.as_mut().and_then(|it| it.next());
            // Cannot fail: rows_per_band makes at most MAX_BANDS bands.
            let _ = jobs.push(Job {
                y0: i * rows,
                out: [a, b, c, d],
                lum,
                mask: m,
                saturated: 0,
            });
        }
        let isa = self.isa;
        bands::run(&mut jobs, self.threads, |job| {
            run_job_isa(isa, job, inputs, &mut MergeScratch::zeroed())
        });
        Ok(MergeReport {
            exposures: inputs.frames.len(),
            saturated_pixels: jobs.iter().map(|j| j.saturated).sum(),
        })
    }
}

/// A frame's merge fused with RGBP -> LMSR, prepared once ([`HdrMerger::rows`]) and then run
/// row by row into the caller's row buffers: the pipeline's fused pass merges a row, counts
/// and renders it while it is in L1 (`crate::fused`). Each row gives the same bits as
/// [`HdrMerger::merge_lmsr_without_y`] gives that row.
pub(crate) struct MergeRows<'a> {
    inputs: Inputs<'a>,
    isa: Isa,
}

impl HdrMerger {
    /// Prepares the fused merge of `window` (validated as [`HdrMerger::merge_lmsr`] does).
    pub(crate) fn rows<'a>(
        &self,
        window: &'a ExposureWindow,
        response: &'a Response,
        transform: &ColorTransform,
    ) -> Result<MergeRows<'a>, PipelineError> {
        ColorTransform {
            threads: 1,
            ..*transform
        }
        .validate()?;
        Ok(MergeRows {
            inputs: prepare(window, response, Some(transform.coeffs()))?,
            isa: self.isa,
        })
    }
}

impl MergeRows<'_> {
    /// Exposures merged.
    pub(crate) fn exposures(&self) -> usize {
        self.inputs.frames.len()
    }

    /// Merges row `y` into `out` (L, M, S, R, each of the frame's width) and `mask`; returns
    /// the row's saturated pixels.
    // Not inlined: one call per row, and `tools/bench/callgrind.sh` attributes the fused
    // pass's instructions to its parts by these functions.
    #[inline(never)]
    pub(crate) fn row(
        &self,
        y: usize,
        out: [&mut [f32]; 4],
        mask: &mut [u8],
        scratch: &mut MergeScratch,
    ) -> usize {
        let w = self.inputs.width;
        debug_assert!(out.iter().all(|o| o.len() == w) && mask.len() == w);
        let mut job = Job {
            y0: y,
            out,
            lum: None,
            mask,
            saturated: 0,
        };
        run_job_isa(self.isa, &mut job, &self.inputs, scratch);
        job.saturated
    }
}

/// Validates the window and the response and computes the per-frame constants.
fn prepare<'a>(
    window: &'a ExposureWindow,
    response: &'a Response,
    coeffs: Option<Coeffs>,
) -> Result<Inputs<'a>, PipelineError> {
    if window.is_empty() {
        return Err(PipelineError::value(
            "exposure window",
            "no exposure has been pushed yet; nothing to merge",
        ));
    }
    response.validate()?;
    let lins = std::array::from_fn(|c| match &response.channels[c] {
        Linearisation::Linear => ChannelLin::Linear,
        Linearisation::Lut(lut) => ChannelLin::Lut(&lut[..=response.max_dn as usize]),
    });
    let mut frames = heapless::Vec::new();
    let mut te_min = f32::INFINITY;
    for (planes, meta) in window.iter() {
        // The window validated every frame on push; this keeps the merge honest on its own.
        meta.validate()?;
        let inv = (1.0 / (meta.exposure_s * meta.analogue_gain)) as f32;
        if !(inv.is_finite() && inv > 0.0) {
            return Err(PipelineError::value(
                "exposure_s",
                format!(
                    "frame {}: exposure x gain {:e} s is out of the f32 range",
                    meta.sequence,
                    meta.exposure_s * meta.analogue_gain
                ),
            ));
        }
        let sat = Channel::ALL.map(|c| response.lin(c, response.max_dn) * inv);
        // Cannot fail: a window holds at most MAX_EXPOSURES frames.
        let te = (meta.exposure_s * meta.analogue_gain) as f32;
        te_min = te_min.min(te);
        let _ = frames.push(FrameIn { planes, te, sat });
    }
    Ok(Inputs {
        frames,
        lins,
        max_dn: response.max_dn,
        te_min,
        width: window.width(),
        coeffs,
        capped: window.samples_at_most(response.max_dn),
    })
}

fn check_plane(
    name: &'static str,
    w: usize,
    h: usize,
    window: &ExposureWindow,
) -> Result<(), PipelineError> {
    check_plane_size(name, w, h, window.width(), window.height())
}

fn check_plane_size(
    name: &'static str,
    w: usize,
    h: usize,
    ww: usize,
    wh: usize,
) -> Result<(), PipelineError> {
    if w != ww || h != wh {
        return Err(color::size_error(name, w, h, ww, wh));
    }
    Ok(())
}

/// Runs one band with the instruction set `isa` (checked supported by [`HdrMerger::with_isa`]).
fn run_job_isa(isa: Isa, job: &mut Job<'_>, inp: &Inputs<'_>, s: &mut MergeScratch) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `with_isa` only stores an Isa that `is_supported` on this CPU.
        Isa::Avx512 => unsafe { x86::run_job_avx512(job, inp, s) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2 => unsafe { x86::run_job_avx2(job, inp, s) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Sse41 => unsafe { x86::run_job_sse41(job, inp, s) },
        // Scalar is the reference: the same source compiled for the baseline target (on
        // aarch64 that already includes NEON, so `Neon` runs it too).
        _ => run_job(job, inp, s, RowKernel::Chunks),
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! The same kernels compiled with wider vectors. No `mul_add` is written anywhere, and
    //! Rust never contracts `a * b + c` on its own, so every version gives the same bits.
    //! The AVX-512 copy runs the AVX2 code but for the all-channel rows.
    use super::{run_job, Inputs, Job, MergeScratch, RowKernel};

    #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
    pub(super) unsafe fn run_job_avx512(job: &mut Job<'_>, inp: &Inputs<'_>, s: &mut MergeScratch) {
        run_job(job, inp, s, RowKernel::Avx512)
    }

    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn run_job_avx2(job: &mut Job<'_>, inp: &Inputs<'_>, s: &mut MergeScratch) {
        run_job(job, inp, s, RowKernel::Avx2)
    }

    #[target_feature(enable = "sse4.1")]
    pub(super) unsafe fn run_job_sse41(job: &mut Job<'_>, inp: &Inputs<'_>, s: &mut MergeScratch) {
        run_job(job, inp, s, RowKernel::Chunks)
    }
}

/// Which kernel merges a row that `all_channels::applies` to (x86_64).
#[derive(Clone, Copy, PartialEq, Eq)]
enum RowKernel {
    /// The portable chunks, channel by channel.
    Chunks,
    /// `all_channels` (only from `run_job_avx2`: the CPU has AVX2 and FMA).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Avx2,
    /// `all_channels_avx512` (only from `run_job_avx512`: the CPU has AVX-512 F/BW/DQ/VL).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Avx512,
}

/// Merges one band, row by row: a row that `all_channels::applies` to with the `kernel`'s
/// row kernel (x86_64), the others chunk by chunk.
#[inline(always)]
fn run_job(job: &mut Job<'_>, inp: &Inputs<'_>, scratch: &mut MergeScratch, kernel: RowKernel) {
    #[cfg(not(target_arch = "x86_64"))]
    let _ = kernel;
    let w = inp.width;
    let rows = job.mask.len() / w;
    let MergeScratch {
        merged,
        flags,
        lins,
    } = scratch;
    for r in 0..rows {
        let y = job.y0 + r;
        #[cfg(target_arch = "x86_64")]
        if let (true, Some(k)) = (kernel != RowKernel::Chunks, all_channels::applies(inp)) {
            let o = r * w;
            let out = job.out.each_mut().map(|p| &mut p[o..o + w]);
            let lum = job.lum.as_deref_mut().map(|l| &mut l[o..o + w]);
            let mask = &mut job.mask[o..o + w];
            let fl = &mut flags[0];
            // SAFETY: `RowKernel::Avx2` comes only from `run_job_avx2`, reached with
            // `Isa::Avx2`, `RowKernel::Avx512` only from `run_job_avx512`, reached with
            // `Isa::Avx512`; `with_isa` admits each only on a CPU that has it.
            job.saturated += unsafe {
                if kernel == RowKernel::Avx512 {
                    all_channels_avx512::merge_row(inp, k, y, out, lum, mask, fl)
                } else {
                    all_channels::merge_row(inp, k, y, out, lum, mask, fl)
                }
            };
            continue;
        }
        let mut x0 = 0;
        while x0 < w {
            let len = CHUNK.min(w - x0);
            let o = r * w + x0;
            let mut any = false;
            for (c, (m, f)) in merged.iter_mut().zip(flags.iter_mut()).enumerate() {
                any |= merge_channel(c, inp, y, x0, &mut m[..len], &mut f[..len], lins);
            }
            let [m0, m1, m2, m3] = &*merged;
            let m = [&m0[..len], &m1[..len], &m2[..len], &m3[..len]];
            let out = job.out.each_mut().map(|p| &mut p[o..o + len]);
            match (&inp.coeffs, job.lum.as_deref_mut()) {
                (Some(k), Some(lum)) => transform_rows(k, m, out, &mut lum[o..o + len]),
                (Some(k), None) => transform_rows_lmsr(k, m, out, len),
                (None, _) => {
                    for (dst, src) in out.into_iter().zip(m) {
                        dst.copy_from_slice(src);
                    }
                }
            }
            let mask = &mut job.mask[o..o + len];
            if !any {
                // No flag in the chunk (the common case): the narrowing and the count below
                // had cost 2.4 instructions per pixel.
                mask.fill(0);
            } else {
                let mut saturated = 0usize;
                let [f0, f1, f2, f3] = &*flags;
                for (i, m) in mask.iter_mut().enumerate() {
                    let f = f0[i] | f1[i] | f2[i] | f3[i];
                    // At most 15 (four bits): the truncating cast is exact.
                    *m = f as u8;
                    saturated += usize::from(f != 0);
                }
                job.saturated += saturated;
            }
            x0 += len;
        }
    }
}

/// One matrix row on a pixel's merged R, G, B, P, in the order of `color::transform_rows`
/// (so the same bits).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn dot(k: [f32; 4], m: [f32; 4]) -> f32 {
    k[0] * m[0] + k[1] * m[1] + k[2] * m[2] + k[3] * m[3]
}

/// Merges channel `c` of pixels `x0 .. x0 + out.len()` of row `y` into `out` and writes
/// `flags`: the channel's bit where no exposure measured it but one saturated it, else 0;
/// returns whether it set any.
#[inline(always)]
fn merge_channel(
    c: usize,
    inp: &Inputs<'_>,
    y: usize,
    x0: usize,
    out: &mut [f32],
    flags: &mut [u32],
    lins: &mut [[f32; CHUNK]; 4],
) -> bool {
    let k = Kernel {
        max_dn: inp.max_dn,
        bit: 1u32 << c,
        te_min: inp.te_min,
    };
    match inp.lins[c] {
        ChannelLin::Linear => k.channel::<false>(&[], c, inp, y, x0, out, flags, lins),
        ChannelLin::Lut(lut) => k.channel::<true>(lut, c, inp, y, x0, out, flags, lins),
    }
}

/// The per-pixel arithmetic of the merge.
#[derive(Clone, Copy)]
struct Kernel {
    max_dn: u16,
    bit: u32,
    te_min: f32,
}

impl Kernel {
    /// Picks the loop for the window's length: brackets of 1 to 4 exposures (video brackets
    /// are 2-4) keep every sum in registers; longer ones (offline stacks) accumulate frame by
    /// frame in stack arrays, with the same operations in the same order (so the same bits).
    /// `LUT`: the channel has a LUT (`lut`, `max_dn + 1` entries), else it is linear.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn channel<const LUT: bool>(
        self,
        lut: &[f32],
        c: usize,
        inp: &Inputs<'_>,
        y: usize,
        x0: usize,
        out: &mut [f32],
        flags: &mut [u32],
        lins: &mut [[f32; CHUNK]; 4],
    ) -> bool {
        let fr = &inp.frames[..];
        let n = out.len();
        let row = |k: usize| &fr[k].planes.planes[c].row(y)[x0..x0 + n];
        // lin(z) of a LUT channel, gathered frame by frame before the vector loop (a gather
        // inside it would keep the whole loop scalar). Scratch from the caller, so a linear
        // channel does not clear it.
        if LUT && fr.len() <= 4 {
            for (k, l) in lins.iter_mut().enumerate().take(fr.len()) {
                self.gather(lut, row(k), &mut l[..n]);
            }
        }
        let [l0, l1, l2, l3] = &*lins;
        let (l0, l1, l2, l3) = (&l0[..n], &l1[..n], &l2[..n], &l3[..n]);
        let te = |k: usize| fr[k].te;
        let sat = |k: usize| fr[k].sat[c];
        match fr.len() {
            1 => self.fused::<1, LUT>([row(0)], [l0], [te(0)], [sat(0)], out, flags),
            2 => self.fused::<2, LUT>(
                [row(0), row(1)],
                [l0, l1],
                [te(0), te(1)],
                [sat(0), sat(1)],
                out,
                flags,
            ),
            3 => self.fused::<3, LUT>(
                [row(0), row(1), row(2)],
                [l0, l1, l2],
                [te(0), te(1), te(2)],
                [sat(0), sat(1), sat(2)],
                out,
                flags,
            ),
            4 => self.fused::<4, LUT>(
                [row(0), row(1), row(2), row(3)],
                [l0, l1, l2, l3],
                [te(0), te(1), te(2), te(3)],
                [sat(0), sat(1), sat(2), sat(3)],
                out,
                flags,
            ),
            _ => self.accumulated::<LUT>(lut, fr, c, y, x0, out, flags),
        }
    }

    /// `out[i] = lut[min(zs[i], max_dn)]`.
    #[inline(always)]
    fn gather(self, lut: &[f32], zs: &[u16], out: &mut [f32]) {
        // One check here lets the compiler drop the per-sample bounds check: `lut` has
        // `max_dn + 1` entries (validated) and every index is at most `max_dn`.
        let Some(lut) = lut.get(..=self.max_dn as usize) else {
            return;
        };
        for (o, &z) in out.iter_mut().zip(zs) {
            *o = lut[z.min(self.max_dn) as usize];
        }
    }

    /// One sample's terms: `lin(z) w(z)`, `w(z) te` and the clamped DN `z` (all f32;
    /// branch-free). `l` is `lin(z)` for a LUT channel; a linear channel uses `z` itself. `te`
    /// is the frame's exposure x gain.
    #[inline(always)]
    fn sample<const LUT: bool>(self, zi: u16, l: f32, te: f32) -> Acc {
        let zc = zi.min(self.max_dn);
        let z = f32::from(zc);
        let a = f32::from(self.max_dn) - z;
        let w = if z < a { z } else { a };
        let lin = if LUT { l } else { z };
        Acc {
            num: lin * w,
            den: w * te,
            zsum: z,
        }
    }

    /// Adds one sample to the sums: `num += lin(z) w(z)`, `den += w(z) te` (`den` is 0
    /// exactly when no sample was usable: every `w` was 0) and `zsum += z` (0 exactly when
    /// every DN was 0: they are integers).
    #[inline(always)]
    fn add<const LUT: bool>(self, zi: u16, l: f32, te: f32, acc: Acc) -> Acc {
        let s = self.sample::<LUT>(zi, l, te);
        Acc {
            num: acc.num + s.num,
            den: acc.den + s.den,
            zsum: acc.zsum + s.zsum,
        }
    }

    /// The merged value (0 where no sample was usable: [`Kernel::fix_saturated`] then puts
    /// the bound there) and the flag bit: no usable sample (`den == 0`) but a non-zero DN,
    /// which must then have been saturated.
    #[inline(always)]
    fn finish(self, acc: Acc) -> (f32, u32) {
        // `den` is 0 exactly when every weight was 0, and then `num` is 0 too (0 / te_min).
        // Else it is at least `te_min` (a weight is an integer >= 1, `1 * te` is exact and the
        // terms are >= 0), so the max leaves it unchanged: one `maxps` where a compare and a
        // blend against 1.0 gave the same bits.
        let den = if acc.den > self.te_min {
            acc.den
        } else {
            self.te_min
        };
        let flagged = (acc.den == 0.0) & (acc.zsum > 0.0);
        (acc.num / den, if flagged { self.bit } else { 0 })
    }

    /// Writes the saturation bound (`lin(max_dn) / (t g)` of the shortest saturated exposure,
    /// i.e. the largest `sat`) where `flags` has this channel's bit. Flagged pixels are rare
    /// (saturated in every exposure), so this is a scan plus a scalar loop over the few.
    #[inline(always)]
    fn fix_saturated(self, rows: &[&[u16]], sat: &[f32], out: &mut [f32], flags: &[u32]) {
        for (i, (o, &f)) in out.iter_mut().zip(flags).enumerate() {
            if f & self.bit != 0 {
                *o = rows
                    .iter()
                    .zip(sat)
                    .filter(|(r, _)| r[i] >= self.max_dn)
                    .fold(0.0, |b: f32, (_, &s)| if s > b { s } else { b });
            }
        }
    }

    /// All `N` exposures per pixel in one loop, sums in registers.
    #[inline(always)]
    fn fused<const N: usize, const LUT: bool>(
        self,
        rows: [&[u16]; N],
        lins: [&[f32]; N],
        te: [f32; N],
        sat: [f32; N],
        out: &mut [f32],
        flags: &mut [u32],
    ) -> bool {
        let n = out.len();
        let rows = rows.map(|r| &r[..n]);
        let lins = lins.map(|l| &l[..n]);
        let flags = &mut flags[..n];
        let pixel = |i: usize| {
            // The first sample starts the sums (no `0 + x`: LLVM must keep those adds, as
            // `0 + -0` is `+0`; every term here is >= 0 but it cannot know).
            let l = if LUT { lins[0][i] } else { 0.0 };
            let mut acc = self.sample::<LUT>(rows[0][i], l, te[0]);
            for k in 1..N {
                let l = if LUT { lins[k][i] } else { 0.0 };
                acc = self.add::<LUT>(rows[k][i], l, te[k], acc);
            }
            self.finish(acc)
        };
        // Whether any pixel was flagged, OR-reduced in the same loop (a scan of the flags
        // afterwards cost 3.6 instructions per pixel).
        let mut any = 0u32;
        for i in 0..n {
            let (v, fl) = pixel(i);
            out[i] = v;
            flags[i] = fl;
            any |= fl;
        }
        if any != 0 {
            self.fix_saturated(&rows, &sat, out, flags);
        }
        any != 0
    }

    /// Any number of exposures: frame by frame into stack accumulators, the same operations
    /// in the same order as [`Kernel::fused`].
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn accumulated<const LUT: bool>(
        self,
        lut: &[f32],
        frames: &[FrameIn<'_>],
        c: usize,
        y: usize,
        x0: usize,
        out: &mut [f32],
        flags: &mut [u32],
    ) -> bool {
        let n = out.len();
        let mut acc = [Acc::default(); CHUNK];
        let mut lin = [0.0f32; CHUNK];
        let (acc, lin) = (&mut acc[..n], &mut lin[..n]);
        for f in frames {
            let zs = &f.planes.planes[c].row(y)[x0..x0 + n];
            if LUT {
                self.gather(lut, zs, lin);
            }
            for i in 0..n {
                acc[i] = self.add::<LUT>(zs[i], lin[i], f.te, acc[i]);
            }
        }
        let flags = &mut flags[..n];
        for i in 0..n {
            let (v, f) = self.finish(acc[i]);
            out[i] = v;
            flags[i] = f;
        }
        // Flagged pixels: the bound, frame by frame as in `fix_saturated`.
        let any = flags.iter().any(|&f| f & self.bit != 0);
        if any {
            for (i, o) in out.iter_mut().enumerate() {
                if flags[i] & self.bit != 0 {
                    *o = frames
                        .iter()
                        .filter(|f| f.planes.planes[c].row(y)[x0 + i] >= self.max_dn)
                        .fold(0.0, |b: f32, f| if f.sat[c] > b { f.sat[c] } else { b });
                }
            }
        }
        any
    }
}

/// The running sums of one pixel and channel.
#[derive(Clone, Copy, Default)]
struct Acc {
    num: f32,
    den: f32,
    zsum: f32,
}

/// The slow reference of one channel of one pixel, in f64, straight from the definition:
/// `samples` are `(dn, exposure_s * analogue_gain)` of each exposure. Returns the merged value
/// and whether the channel is flagged saturated. The kernels are tested against it.
pub fn merge_sample_reference(
    response: &Response,
    c: Channel,
    samples: &[(u16, f64)],
) -> (f64, bool) {
    let (mut num, mut den, mut bound) = (0.0f64, 0.0f64, 0.0f64);
    for &(z, te) in samples {
        let w = f64::from(hat_weight(z, response.max_dn));
        num += w * f64::from(response.lin(c, z));
        den += w * te;
        if z >= response.max_dn {
            bound = bound.max(f64::from(response.lin(c, response.max_dn)) / te);
        }
    }
    if den > 0.0 {
        (num / den, false)
    } else {
        (bound, bound > 0.0)
    }
}
