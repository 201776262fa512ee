//! The render's final step with AVX-512 (`Isa::Avx512` on a CPU with AVX512VBMI): the 16-lane
//! copy of `kernel::finish_rgb8_avx2`, dispatched from `kernel::finish_rgb8`. Per 16 pixels:
//! `f = gain * post * dim` and the three channels `hdr * f`, the in-cube test on the
//! channels' bits as unsigned integers (one compare into a lane mask), [`gamut_map`] per lane
//! where some lane is outside the cube, the saturated pixels' mask (one test of 16 mask
//! bytes; where one is set, a lane mask selects 1 and its lanes are counted), the table
//! encode (one 16-lane gather per channel through `Encoder::vector_parts`: the code in each
//! lane's top byte) and the interleaving into 48 bytes of RGB8 by two byte permutes (`vpermt2b`
//! picks R and G from two vectors, a masked `vpermb` merges B) and one masked 48-byte store
//! (no store past the row, so one loop serves the whole row). A row's last `w % 16` pixels run
//! the AVX2 step.
//!
//! The same numbers as the AVX2 step: the same products in the same order, the same clamps
//! and table arithmetic per lane, [`gamut_map`] on the same lanes' values (it leaves in-cube
//! lanes bit for bit unchanged, so taking it on a block of 16 instead of 8 changes no value),
//! so every code is the scalar reference's (`tests::avx512_final_step_gives_the_avx2_codes`
//! on random rows of several widths with saturated pixels, NaN and infinities, and
//! `render::tests` against `Encoder::encode`).
//!
//! Measured: the common run (in the cube, no saturated pixel) is 43 instructions per 16
//! pixels (2.7 a pixel) against the AVX2 loop's 50 per 8 (6.3); LLVM vectorises the per-lane
//! [`gamut_map`] loop of the other runs (16 lanes, masked). In time the step is bound by the
//! gathers (48 table reads per 16 pixels either way): a 1320x736 frame's rows (eight rows in
//! cache, `tests::speed_of_the_avx512_final_step`, least of 20) take 0.76 ms with AVX2 and
//! 0.71 with AVX-512 in the cube, 0.81 / 0.79 with 0.1% of the channels outside it, 1.39 /
//! 1.23 with 2%; in `mesopic bench` see docs/perf.md, "AVX-512 slice and final step".
//! In `mesopic bench` (the fused pass, both loops on) the render rows are no faster than
//! with `--isa avx2` and the merge rows (AVX2 code under both) 2-9% slower: the 512-bit
//! instructions seem to lower the clock for the whole pass (docs/perf.md).

use std::arch::x86_64::*;

use super::encode::Encoder;
use super::kernel::{finish_rgb8_avx2, gamut_map, FinishIn, FinishK};

/// The bytes R and G of the interleaved 48: byte `3 q` from byte `4 q + 3` (the code of lane
/// `q`) of the first vector, byte `3 q + 1` from the same byte of the second (index bit 6);
/// the B bytes and the 16 past the 48 take byte 0 (written over, or not stored).
const PICK_RG: [u8; 64] = {
    let mut t = [0u8; 64];
    let mut j = 0;
    while j < 48 {
        let q = (j / 3) as u8;
        match j % 3 {
            0 => t[j] = 4 * q + 3,
            1 => t[j] = 64 + 4 * q + 3,
            _ => {}
        }
        j += 1;
    }
    t
};

/// The bytes B: byte `3 q + 2` from byte `4 q + 3` of the third vector (merged under
/// [`B_BYTES`]).
const PICK_B: [u8; 64] = {
    let mut t = [0u8; 64];
    let mut j = 2;
    while j < 48 {
        t[j] = 4 * (j / 3) as u8 + 3;
        j += 3;
    }
    t
};

/// The byte positions of B among the first 48 (`3 q + 2`).
const B_BYTES: u64 = {
    let mut m = 0u64;
    let mut j = 2;
    while j < 48 {
        m |= 1 << j;
        j += 3;
    }
    m
};

/// The 48 bytes of 16 pixels' RGB8 in the 64 of a vector.
const STORE_BYTES: u64 = (1 << 48) - 1;

/// The encoder's vector table in AVX-512 registers (`kernel::Avx2Codes` on 16 lanes).
struct Codes {
    sh: __m128i,
    /// The least value the table indexes (every value below it codes 0, as it does).
    lo: __m512,
    /// The table's address minus its first cell's offset: indexed by the cell itself (only
    /// cells in the table are read).
    table: *const i32,
    pick_rg: __m512i,
    pick_b: __m512i,
}

impl Codes {
    /// # Safety
    /// The CPU must have AVX-512 F; `enc` outlives every use (the table is read through a
    /// pointer).
    #[inline(always)]
    unsafe fn new(enc: &Encoder) -> Codes {
        let (table, shift, cell, lo) = enc.vector_parts();
        // SAFETY: the caller's CPU; the loads read the two 64-byte constants.
        unsafe {
            Codes {
                sh: _mm_cvtsi32_si128(shift as i32),
                lo: _mm512_set1_ps(lo),
                table: (table.as_ptr() as *const i32).wrapping_sub(cell as usize),
                pick_rg: _mm512_loadu_si512(PICK_RG.as_ptr() as *const __m512i),
                pick_b: _mm512_loadu_si512(PICK_B.as_ptr() as *const __m512i),
            }
        }
    }

    /// The codes of 16 values at most 1 or NaN (clamped here to at least the table's least
    /// value, NaN to it), each in its lane's top byte (the rest is not zero).
    ///
    /// # Safety
    /// The CPU must have AVX-512 F; no lane of `v` above 1 (the index would pass the table's
    /// end).
    #[inline(always)]
    unsafe fn code(&self, v: __m512) -> __m512i {
        // SAFETY: every index is a cell of the table (the caller's bound, the clamp).
        unsafe {
            // max returns its second operand on NaN: NaN to `lo`.
            let bits = _mm512_castps_si512(_mm512_max_ps(v, self.lo));
            let e = _mm512_i32gather_epi32::<4>(_mm512_srl_epi32(bits, self.sh), self.table);
            _mm512_add_epi32(e, bits)
        }
    }

    /// Stores 16 pixels' codes ([`Codes::code`]) as 48 interleaved bytes R, G, B at `dst`.
    ///
    /// # Safety
    /// The CPU must have AVX-512 BW and VBMI; `dst` is valid for 48 bytes of writes.
    #[inline(always)]
    unsafe fn store(&self, r: __m512i, g: __m512i, b: __m512i, dst: *mut u8) {
        // SAFETY: the caller's CPU and bounds (the masked store writes the first 48 bytes).
        unsafe {
            let rg = _mm512_permutex2var_epi8(r, self.pick_rg, g);
            let rgb = _mm512_mask_permutexvar_epi8(rg, B_BYTES, self.pick_b, b);
            _mm512_mask_storeu_epi8(dst as *mut i8, STORE_BYTES, rgb);
        }
    }
}

/// `kernel::finish_rgb8_avx2` 16 pixels at a time (module docs): the same arguments, the same
/// codes; returns the row's saturated pixels.
///
/// # Safety
/// The CPU must have AVX-512 F/BW/DQ/VL/VBMI and AVX2.
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx512vbmi,avx2,fma")]
pub(super) unsafe fn finish_rgb8_avx512(
    k: &FinishK,
    inp: FinishIn<'_>,
    enc: &Encoder,
    out: &mut [u8],
) -> u64 {
    let w = inp
        .mask
        .len()
        .min(inp.gains.len())
        .min(inp.post.len())
        .min(inp.rgb[0].len())
        .min(inp.rgb[1].len())
        .min(inp.rgb[2].len())
        .min(out.len() / 3);
    let mut saturated = 0u64;
    let mut x = 0;
    // SAFETY (whole block): loads read x..x + 16 <= w of rows at least w long; the stores
    // write 3x..3x + 48 <= 3w; every value given to `Codes::code` is at most 1 (in-cube
    // lanes, the clamped gamut-mapped ones, white).
    unsafe {
        let codes = Codes::new(enc);
        let zero = _mm512_setzero_ps();
        let one = _mm512_set1_ps(1.0);
        let dim = _mm512_set1_ps(k.dim);
        let one_bits = _mm512_castps_si512(one);
        let o = out.as_mut_ptr();
        while x + 16 <= w {
            let f = _mm512_mul_ps(
                _mm512_mul_ps(
                    _mm512_loadu_ps(inp.gains.as_ptr().add(x)),
                    _mm512_loadu_ps(inp.post.as_ptr().add(x)),
                ),
                dim,
            );
            let mut c = [
                _mm512_mul_ps(_mm512_loadu_ps(inp.rgb[0].as_ptr().add(x)), f),
                _mm512_mul_ps(_mm512_loadu_ps(inp.rgb[1].as_ptr().add(x)), f),
                _mm512_mul_ps(_mm512_loadu_ps(inp.rgb[2].as_ptr().add(x)), f),
            ];
            // Inside the cube where the bits of every channel, as unsigned, are at most 1.0's:
            // +0 to 1 (negatives, -0 and NaN are above; -0, which is inside, then only takes
            // the exact per-lane path below).
            let top_bits = _mm512_max_epu32(
                _mm512_castps_si512(c[0]),
                _mm512_max_epu32(_mm512_castps_si512(c[1]), _mm512_castps_si512(c[2])),
            );
            if _mm512_cmple_epu32_mask(top_bits, one_bits) != 0xffff {
                let mut a = [[0.0f32; 16]; 3];
                for ch in 0..3 {
                    _mm512_storeu_ps(a[ch].as_mut_ptr(), c[ch]);
                }
                // Lane by lane over three arrays (LLVM vectorises this loop, masked).
                #[allow(clippy::needless_range_loop)]
                for i in 0..16 {
                    let m = gamut_map([a[0][i], a[1][i], a[2][i]], k.yw, true);
                    for ch in 0..3 {
                        a[ch][i] = m[ch];
                    }
                }
                for ch in 0..3 {
                    // Clamp to [0, 1] with NaN to 0 (max/min return their second operand on
                    // NaN); in-cube lanes are there already, so only this path clamps.
                    let v = _mm512_loadu_ps(a[ch].as_ptr());
                    c[ch] = _mm512_min_ps(_mm512_max_ps(v, zero), one);
                }
            }
            let mb = _mm_loadu_si128(inp.mask.as_ptr().add(x) as *const __m128i);
            // Most runs of 16 have no saturated pixel: one test of the mask bytes.
            if _mm_testz_si128(mb, mb) != 0 {
                codes.store(
                    codes.code(c[0]),
                    codes.code(c[1]),
                    codes.code(c[2]),
                    o.add(3 * x),
                );
                x += 16;
                continue;
            }
            let white = _mm_test_epi8_mask(mb, mb);
            saturated += u64::from(white.count_ones());
            let code = |ch: usize| codes.code(_mm512_mask_mov_ps(c[ch], white, one));
            codes.store(code(0), code(1), code(2), o.add(3 * x));
            x += 16;
        }
        // The last w % 16 pixels: the AVX2 step.
        let tail = FinishIn {
            gains: &inp.gains[x..w],
            post: &inp.post[x..w],
            rgb: [&inp.rgb[0][x..w], &inp.rgb[1][x..w], &inp.rgb[2][x..w]],
            mask: &inp.mask[x..w],
        };
        saturated += finish_rgb8_avx2(k, tail, enc, &mut out[3 * x..3 * w]);
    }
    saturated
}

#[cfg(test)]
mod tests {
    use crate::isa::Isa;
    use crate::render::display::{DisplayModel, DisplayParams, Transfer};
    use crate::render::encode::Encoder;
    use crate::render::kernel::{finish_rgb8, FinishIn, FinishK};

    /// A small deterministic generator.
    struct Lcg(u64);

    impl Lcg {
        fn unit(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
        /// Mostly in the cube, some lanes beyond either side, a few NaN and infinities.
        fn channel(&mut self) -> f32 {
            match (self.unit() * 100.0) as u32 {
                0 => f32::NAN,
                1 => f32::INFINITY,
                2 => f32::NEG_INFINITY,
                3 => -0.0,
                4 => 0.0,
                5..=9 => -0.3 * self.unit(),
                10..=14 => 1.0 + self.unit(),
                _ => self.unit(),
            }
        }
    }

    #[test]
    #[ignore = "timing; run with --ignored --nocapture"]
    fn speed_of_the_avx512_final_step() {
        let (w, h) = (1320, 736);
        let mut rng = Lcg(9);
        const OUT: f32 = 0.001;
        let enc = Encoder::new(Transfer::Srgb);
        let yw = DisplayModel::new(DisplayParams::default())
            .unwrap()
            .luminance_row();
        // Eight rows (in cache, as the renderer's band-local rows are) for a frame of 736,
        // in the cube but for a share `OUT` of the lanes (below black).
        let n = w * 8;
        let rgb: [Vec<f32>; 3] = std::array::from_fn(|_| {
            (0..n)
                .map(|_| {
                    let u = rng.unit();
                    if u < OUT {
                        -0.01
                    } else {
                        u
                    }
                })
                .collect()
        });
        let gains: Vec<f32> = (0..n).map(|_| rng.unit()).collect();
        let post: Vec<f32> = (0..n).map(|_| rng.unit()).collect();
        let mask: Vec<u8> = (0..n).map(|i| u8::from(i % 5000 == 0)).collect();
        let k = FinishK { dim: 1.0, yw };
        let mut lin = vec![0.0f32; 3 * w];
        let mut out = vec![0u8; 3 * w];
        let mut best = [f64::INFINITY; 2];
        for _ in 0..20 {
            for (j, isa) in [Isa::Avx2, Isa::Avx512].into_iter().enumerate() {
                let t = std::time::Instant::now();
                for y in 0..h {
                    let r = (y % 8) * w..(y % 8 + 1) * w;
                    let inp = FinishIn {
                        gains: &gains[r.clone()],
                        post: &post[r.clone()],
                        rgb: [&rgb[0][r.clone()], &rgb[1][r.clone()], &rgb[2][r.clone()]],
                        mask: &mask[r],
                    };
                    finish_rgb8(isa, &k, inp, &enc, &mut lin, &mut out);
                }
                best[j] = best[j].min(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        println!(
            "finish_rgb8 1320x736: avx2 {:.3} ms, avx512 {:.3} ms (least of 20)",
            best[0], best[1]
        );
    }

    #[test]
    fn avx512_final_step_gives_the_avx2_codes() {
        if !Isa::Avx512.is_supported() || !std::arch::is_x86_feature_detected!("avx512vbmi") {
            return;
        }
        let mut rng = Lcg(5);
        let yw = DisplayModel::new(DisplayParams::default())
            .unwrap()
            .luminance_row();
        for transfer in [Transfer::Srgb, Transfer::Gamma(2.2), Transfer::Linear] {
            let enc = Encoder::new(transfer);
            // Runs of 16 with tails of 5, 0, 1 and 1 pixels (the tail's AVX2 runs of 8 and
            // per-pixel end included).
            for w in [645, 640, 17, 1] {
                // Rows in the cube (the common path), rows with lanes outside it, rows with
                // saturated pixels; gains and post with zeros and infinities too.
                for (outside, sat_every) in [(false, 0), (true, 0), (false, 7), (true, 3)] {
                    let rgb: [Vec<f32>; 3] = std::array::from_fn(|_| {
                        (0..w)
                            .map(|_| if outside { rng.channel() } else { rng.unit() })
                            .collect()
                    });
                    let gains: Vec<f32> = (0..w)
                        .map(|_| match (rng.unit() * 200.0) as u32 {
                            0 if outside => f32::INFINITY,
                            1 => 0.0,
                            _ => rng.unit(),
                        })
                        .collect();
                    let post: Vec<f32> = (0..w).map(|_| rng.unit()).collect();
                    let mask: Vec<u8> = (0..w)
                        .map(|i| u8::from(sat_every > 0 && (i * 13 + 5) % sat_every == 0))
                        .collect();
                    let k = FinishK { dim: 0.9, yw };
                    let inp = FinishIn {
                        gains: &gains,
                        post: &post,
                        rgb: [&rgb[0], &rgb[1], &rgb[2]],
                        mask: &mask,
                    };
                    let mut lin = vec![0.0f32; 3 * w];
                    let (mut a, mut b) = (vec![0u8; 3 * w], vec![0u8; 3 * w]);
                    let sa = finish_rgb8(Isa::Avx2, &k, inp, &enc, &mut lin, &mut a);
                    let sb = finish_rgb8(Isa::Avx512, &k, inp, &enc, &mut lin, &mut b);
                    let want = mask.iter().filter(|&&m| m != 0).count() as u64;
                    assert_eq!((sa, sb), (want, want), "{transfer:?} w {w}");
                    assert_eq!(a, b, "{transfer:?} w {w} outside {outside} sat {sat_every}");
                    let mut s = vec![0u8; 3 * w];
                    finish_rgb8(Isa::Scalar, &k, inp, &enc, &mut lin, &mut s);
                    assert_eq!(b, s, "{transfer:?} w {w}: the scalar reference");
                }
            }
        }
    }
}
