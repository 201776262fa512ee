//! Row bands: how the radiance and colour stages split a frame for rayon, decided in one place.
//!
//! A stage builds one job per band (its rows of every output, as disjoint `&mut` slices) in a
//! fixed-capacity `heapless::Vec`, then [`run`] processes them: serially when `threads == 1`
//! (no rayon call at all, so nothing is allocated), otherwise with `par_iter_mut` inside the
//! caller's rayon pool (wrap the call in `pool.install(..)` to choose it; otherwise rayon's
//! global pool runs it).

use rayon::prelude::*;

use crate::error::PipelineError;

/// The most bands a frame is cut into. Why 64: enough for 16 threads at [`BANDS_PER_THREAD`],
/// and a job list this short lives on the stack.
pub const MAX_BANDS: usize = 64;

/// Bands per thread. Why 4: on a board whose cores are shared with other work, smaller bands let
/// rayon move work to the idle core, while each band stays hundreds of rows long (1320x736 at
/// two threads: 92 rows), so the per-band overhead stays negligible.
const BANDS_PER_THREAD: usize = 4;

/// Checks a `threads` setting (1 = serial).
pub fn check_threads(threads: usize) -> Result<(), PipelineError> {
    if (1..=MAX_BANDS).contains(&threads) {
        Ok(())
    } else {
        Err(PipelineError::value(
            "threads",
            format!("{threads}; expected 1 (serial) to {MAX_BANDS}"),
        ))
    }
}

/// Rows per band for a frame of `height` rows run with `threads` threads (at least 1).
pub fn rows_per_band(height: usize, threads: usize) -> usize {
    let bands = if threads <= 1 {
        1
    } else {
        (threads * BANDS_PER_THREAD).min(MAX_BANDS)
    };
    height.div_ceil(bands.clamp(1, height.max(1))).max(1)
}

/// Runs `f` on every job: in order on this thread when `threads == 1`, else in parallel in the
/// current rayon pool.
pub fn run<J: Send, F: Fn(&mut J) + Sync + Send>(jobs: &mut [J], threads: usize, f: F) {
    if threads <= 1 || jobs.len() <= 1 {
        jobs.iter_mut().for_each(f);
    } else {
        jobs.par_iter_mut().for_each(f);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_cover_every_row_and_respect_the_cap() {
        for height in [1usize, 2, 7, 736, 1000] {
            for threads in [1usize, 2, 3, 16, 64] {
                let r = rows_per_band(height, threads);
                let bands = height.div_ceil(r);
                assert!(r >= 1 && bands <= MAX_BANDS, "{height} {threads}");
                assert!(bands * r >= height && (bands - 1) * r < height);
                if threads == 1 {
                    assert_eq!(bands, 1);
                }
            }
        }
        assert!(check_threads(0).is_err() && check_threads(65).is_err());
        assert!(check_threads(1).is_ok() && check_threads(64).is_ok());
    }
}
