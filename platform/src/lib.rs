//! # mesopic-platform
//!
//! The hardware boundary of mesopic: camera sources (V4L2, libcamera, Aravis GigE), GPIO lines,
//! display and record sinks, recorded-clip replay and the virtual RGBP camera, each behind the
//! same small traits so the pipeline never knows which it is fed by.
//!
//! Nothing lives here yet: the traits and backends arrive with the live-backend issue. What this
//! crate holds today is the re-export of the frame types every backend will produce.

pub use mesopic_pipeline::{FrameMeta, MosaicView};
