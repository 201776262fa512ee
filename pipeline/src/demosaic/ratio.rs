//! The paper's step 5: restore the colour planes' high frequencies from the panchromatic plane,
//! `C_high = P_high / P_c,low * C_low`, per pixel.
//!
//! In f32 with one rounding rule (IEEE multiply and divide are correctly rounded on every CPU
//! this runs on, and Rust never fuses them), so the result is bit-identical on x86_64 and
//! aarch64 and between the scalar and vectorised rows. Where `P_c,low` is below the floor (dark
//! noise), the ratio means nothing and `C_low` is kept.

use super::simd::multiversion;

/// One pixel: the reference and the definition the row kernel follows.
#[inline(always)]
pub fn ratio_pixel(p_high: u16, p_c_low: u16, c_low: u16, floor: u16, max: u16) -> u16 {
    ratio_i32(p_high, p_c_low as i32, c_low as i32, floor, max) as u16
}

/// [`ratio_pixel`] on `P_c,low` and `C_low` given as i32 in `0..=65535` (the same value, as
/// i32): the fused restore computes both in 32-bit lanes and never narrows them to u16.
#[inline(always)]
pub fn ratio_i32(p_high: u16, p_c_low: i32, c_low: i32, floor: u16, max: u16) -> i32 {
    // Branch-free so the row loop vectorises: divide by at least 1, then select.
    let v = (p_high as f32 * c_low as f32) / p_c_low.max(1) as f32 + 0.5;
    // A plain compare rather than `f32::min` (whose NaN rule costs instructions; v is finite).
    let v = if v < max as f32 { v } else { max as f32 };
    // SAFETY: v is in [0.5, 65535] (non-negative operands, a divisor of at least 1, capped at
    // `max`), so truncation to i32 is defined; the unchecked form lets the loop vectorise.
    let restored = unsafe { v.to_int_unchecked::<i32>() };
    if p_c_low < floor.max(1) as i32 {
        c_low
    } else {
        restored
    }
}

/// [`ratio_i32`] on `P_c,low` and `C_low` given as whole numbers in f32 (from
/// [`normalise_whole`](super::layout::normalise_whole)): the same value. Every step is the
/// same IEEE operation on the same values (a whole number below 2^24 is exact in f32, and
/// `max(p_c_low, 1)` is the same whole number either way); the choice between `C_low` and the
/// restored value moves before the truncation, which leaves the whole `C_low` unchanged.
#[inline(always)]
pub fn ratio_whole(p_high: u16, p_c_low: f32, c_low: f32, floor: u16, max: u16) -> i32 {
    // Plain compares for max and min, as in `ratio_i32` (no NaN can occur).
    let d = if p_c_low > 1.0 { p_c_low } else { 1.0 };
    let v = (p_high as f32 * c_low) / d + 0.5;
    let v = if v < max as f32 { v } else { max as f32 };
    let v = if p_c_low < floor.max(1) as f32 {
        c_low
    } else {
        v
    };
    // SAFETY: v is in [0, 65535] (see `ratio_i32`; `c_low` is a whole number in that range).
    unsafe { v.to_int_unchecked::<i32>() }
}

multiversion! {
    /// `c[x] = ratio_pixel(p[x], pcl[x], c[x])` over a row, in place.
    pub fn ratio_row(p: &[u16], pcl: &[u16], c: &mut [u16], floor: u16, max: u16) {
        for ((c, &p), &q) in c.iter_mut().zip(p).zip(pcl) {
            *c = ratio_pixel(p, q, *c, floor, max);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whole_ratio_equals_the_i32_one() {
        let mut seed = 7u64;
        let mut next = |n: u32| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) % n as u64) as i32
        };
        for i in 0..200_000 {
            // Small quotients (the floor and the divide-by-one guard) as well as the whole range.
            let top = if i % 2 == 0 { 8 } else { 65536 };
            let (p, pcl, cl) = (next(65536) as u16, next(top), next(65536));
            for (floor, max) in [(2, 4095), (0, 65535), (5, 16383)] {
                assert_eq!(
                    ratio_whole(p, pcl as f32, cl as f32, floor, max),
                    ratio_i32(p, pcl, cl, floor, max),
                    "p {p} pcl {pcl} cl {cl} floor {floor} max {max}"
                );
            }
        }
    }

    #[test]
    fn flat_ratio_is_identity_and_edges_scale() {
        assert_eq!(ratio_pixel(1000, 1000, 321, 2, 4095), 321);
        assert_eq!(ratio_pixel(2000, 1000, 321, 2, 4095), 642);
        assert_eq!(
            ratio_pixel(4000, 1000, 2000, 2, 4095),
            4095,
            "capped at the maximum"
        );
        assert_eq!(
            ratio_pixel(50, 1, 77, 2, 4095),
            77,
            "below the floor: C_low kept"
        );
        assert_eq!(ratio_pixel(0, 0, 77, 0, 4095), 77, "never divides by zero");
    }
}
