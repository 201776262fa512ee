//! Radiance maps from exposure brackets (paper 3.3, model.md section 2).
//!
//! Per incoming raw frame the caller demosaics once and pushes the `Rgbp<u16>` planes (DN with
//! the black level subtracted) into an [`ExposureWindow`] that keeps the last N exposures; the
//! [`HdrMerger`] then merges the window with the camera [`Response`] into relative radiance
//! (R, G, B, P in linearised DN per second at unit gain) and a saturation mask, or, fused with
//! [`crate::color::ColorTransform`], straight into absolute LMSR and Y. A sliding window gives
//! one output per incoming exposure (also while the window fills).
//!
//! - [`response`]: [`Response`] (linear or a LUT per channel) and the [`hat_weight`];
//! - [`window`]: [`ExposureWindow`], fixed capacity, buffers made in `new`;
//! - [`merge`]: [`HdrMerger`], the weighted merge, the saturation mask and the fused LMSR pass;
//! - `bands`: how frames are cut into row bands for rayon.

pub(crate) mod bands;
pub mod merge;
pub mod response;
pub mod window;

pub use merge::{merge_sample_reference, saturation_bit, HdrMerger, MergeReport};
pub use response::{hat_weight, Linearisation, Response};
pub use window::{ExposureWindow, MAX_EXPOSURES};

#[cfg(test)]
// Tests compare plane by plane and pixel by pixel: indices read clearer than zipped iterators.
#[allow(clippy::needless_range_loop)]
mod tests;
