//! # mesopic-platform
//!
//! The hardware boundary of mesopic: frame sources, recordings and the virtual RGBP camera, each
//! behind the same small traits so the pipeline never knows which it is fed by.
//!
//! - [`source`]: the [`FrameSource`] trait (embedded-hal style, with an [`ErrorKind`] generic
//!   code can act on), the caller-owned [`RawFrameBuf`], brackets and stream statistics.
//! - [`recording`]: MCAP clips: [`recording::ClipWriter`], [`recording::ClipReader`] (also a
//!   frame source), the channel schemas (documented in `platform/README.md`).
//! - [`virtual_camera`]: a physically based RGBP camera: spectral scenes rendered once per
//!   light through the simulated sensor, scaled per frame, with noise, brackets and the
//!   paper's scenarios.
//!
//! - [`sink`]: the [`FrameSink`] trait the display and file sinks implement.
//! - [`backends`]: the camera backends (Aravis, V4L2, libcamera; each behind its cargo
//!   feature) and the pixel-format parsing they share (always built, tested on recorded
//!   buffers); [`gpio`]: strobe outputs and debounced buttons; [`exposure_control`]: the
//!   auto-bracket controller.

pub mod backends;
// Scratch folders of the unit tests (the workspace's shared test helper).
pub mod exposure_control;
pub mod gpio;
pub mod recording;
#[cfg(test)]
#[path = "../../tests/src/scratch.rs"]
mod scratch;
pub mod sink;
pub mod source;
pub mod virtual_camera;

pub use mesopic_pipeline::{FrameMeta, MosaicView};
pub use sink::FrameSink;
pub use source::{
    BracketEntry, BracketSchedule, Error, ErrorKind, ErrorType, FrameFormat, FrameInfo,
    FrameSource, RawFrameBuf, SourceError, StreamStats, MAX_BRACKET,
};
