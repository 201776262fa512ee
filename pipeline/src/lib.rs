//! # mesopic-pipeline
//!
//! The per-frame algorithms of mesopic, from a raw RGBP mosaic to the image a viewer would see:
//! demosaicing ([`demosaic`]), and (in later stages) the HDR merge, RGBP to LMSR, the perceptual
//! model and tone mapping.
//!
//! Rules every module here keeps:
//! - no I/O, no clocks, no threads of its own beyond rayon;
//! - every buffer is made at construction (`new`); per-frame calls borrow their input and write
//!   into caller-provided output, allocating nothing;
//! - every SIMD kernel keeps its scalar reference, selectable through [`isa::Isa`], and is tested
//!   equal to it on random inputs;
//! - bad input is an error value ([`error::PipelineError`]), never a panic.

pub mod alloc_count;
pub mod cfa;
pub mod color;
pub mod demosaic;
pub mod error;
pub mod frame;
mod fused;
pub mod isa;
pub mod model;
pub mod pipeline;
pub mod planes;
pub mod radiance;
pub mod render;

pub use cfa::{CfaTile, Channel};
pub use error::PipelineError;
pub use frame::{FrameMeta, MosaicView};
pub use isa::Isa;
pub use planes::{Plane, Rgbp};
