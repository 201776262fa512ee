//! Clips: MCAP recordings of raw frames (and optionally processed frames, telemetry and the
//! virtual camera's ground truth), written with [`ClipWriter`] and read back, frame by frame
//! into a caller buffer, with [`ClipReader`] (which is also a [`crate::FrameSource`]). The
//! channel schemas are in [`schema`] and documented for users in `platform/README.md`.
//!
//! Reading is linear (the `mcap` crate's sans-io reader over a buffered file), so a clip that
//! was cut short, by a crash or a full disk, gives back every whole frame before the cut; the
//! [`ClipReport`] says that it was truncated and how many frames were recovered, and lists
//! gaps in the sequence numbers. A recording whose writer was killed ends in a chunk that was
//! never closed (its header is a placeholder); the reader salvages that chunk's whole messages
//! too, so every frame whose bytes reached the OS is recovered. The writer's [`FlushPolicy`]
//! bounds what can be lost (see [`writer`]).

pub mod mcap_writer;
pub mod reader;
pub mod schema;
pub mod writer;

pub use reader::{inspect, ClipReader, ClipReport, Gap};
pub use schema::{SceneTruth, Telemetry};
pub use writer::{
    ClipWriter, FlushPolicy, RecordingOptions, SyncPolicy, WriteFailureKind, CLIP_METADATA_NAME,
};

use std::fmt;

/// Why a clip could not be written or read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ClipError {
    /// The file does not exist or cannot be opened.
    NotFound(String),
    /// The file is not an MCAP file (wrong magic bytes, empty).
    NotMcap(String),
    /// The MCAP file has no `/mesopic/raw` channel (or no raw frame at all).
    NoRawChannel(String),
    /// A raw frame or a format is malformed or does not fit.
    Format(String),
    /// Reading or writing failed (disk full, I/O error).
    Io(String),
}

impl ClipError {
    /// True for bad input (exit code 2 in cli.md), false for runtime failures (exit 1).
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, ClipError::Io(_))
    }
}

impl fmt::Display for ClipError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ClipError::NotFound(m)
            | ClipError::NotMcap(m)
            | ClipError::NoRawChannel(m)
            | ClipError::Format(m)
            | ClipError::Io(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for ClipError {}
