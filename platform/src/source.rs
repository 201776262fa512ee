//! The frame-source boundary: one small trait that every camera backend, the virtual camera and
//! recorded-clip replay implement, the caller-owned frame buffer it fills, and the error kinds
//! generic code can react to without knowing the backend (embedded-hal style: each source has
//! its own error type, and every error type answers [`Error::kind`]).
//!
//! The contract in one paragraph: the caller makes one [`RawFrameBuf`] (sized from
//! [`FrameSource::format`]) and calls [`FrameSource::next_frame`] in a loop; each call fills the
//! buffer with the next whole frame and returns its [`FrameInfo`] (the pipeline's
//! [`FrameMeta`] plus the bracket position). Nothing is allocated per frame. Exposure, gain and
//! an exposure bracket are programmed between frames and apply from the next frame on.

use mesopic_pipeline::{CfaTile, FrameMeta, MosaicView, PipelineError};
use std::fmt;

/// What went wrong, in terms generic code can act on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// No frame arrived in time; trying again may succeed.
    Timeout,
    /// A frame arrived damaged (lost packets, short buffer); it was skipped, the stream goes on.
    FrameIncomplete,
    /// The device is gone (unplugged, link down); the stream cannot go on.
    DeviceLost,
    /// The source cannot do what was asked (e.g. set the exposure of a recording).
    Unsupported,
    /// The stream has ended (a recording's last frame was delivered). Not a failure.
    EndOfStream,
    /// Anything else: a bad argument, a buffer that does not fit, a malformed recording.
    Other,
}

impl ErrorKind {
    /// A short lower-case name, e.g. for status lines.
    pub fn name(self) -> &'static str {
        match self {
            ErrorKind::Timeout => "timeout",
            ErrorKind::FrameIncomplete => "frame incomplete",
            ErrorKind::DeviceLost => "device lost",
            ErrorKind::Unsupported => "unsupported",
            ErrorKind::EndOfStream => "end of stream",
            ErrorKind::Other => "error",
        }
    }
}

/// Every source error type reports its [`ErrorKind`].
pub trait Error: fmt::Debug + fmt::Display {
    /// The kind of failure, for generic handling.
    fn kind(&self) -> ErrorKind;
}

/// The error type this crate's sources use: a kind and a one-line message naming the problem.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceError {
    kind: ErrorKind,
    message: String,
}

impl SourceError {
    /// An error of `kind` with a one-line message.
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> SourceError {
        SourceError {
            kind,
            message: message.into(),
        }
    }
    /// The message without the kind.
    pub fn message(&self) -> &str {
        &self.message
    }
}

impl Error for SourceError {
    fn kind(&self) -> ErrorKind {
        self.kind
    }
}

impl fmt::Display for SourceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for SourceError {}

/// Longest exposure bracket a source is asked to cycle through: HDR merges rarely use more than
/// four exposures, eight leaves room for experiments and keeps the schedule `Copy`.
pub const MAX_BRACKET: usize = 8;

/// One exposure of a bracket.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BracketEntry {
    /// Exposure time, seconds.
    pub exposure_s: f64,
    /// Analogue gain, linear (1 = unity).
    pub gain: f64,
}

/// A cycle of exposures: frame `n` of the stream uses entry `n % len`. A single entry is the
/// plain fixed-exposure mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BracketSchedule {
    entries: [BracketEntry; MAX_BRACKET],
    len: usize,
}

impl BracketSchedule {
    /// One fixed exposure at `gain`.
    pub fn single(exposure_s: f64, gain: f64) -> Result<BracketSchedule, SourceError> {
        Self::new(&[BracketEntry { exposure_s, gain }])
    }

    /// A bracket from its entries (1 to [`MAX_BRACKET`]), each with a positive finite exposure
    /// and gain.
    pub fn new(entries: &[BracketEntry]) -> Result<BracketSchedule, SourceError> {
        if entries.is_empty() || entries.len() > MAX_BRACKET {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!(
                    "bracket of {} exposures; expected 1 to {MAX_BRACKET}",
                    entries.len()
                ),
            ));
        }
        for e in entries {
            if !(e.exposure_s.is_finite() && e.exposure_s > 0.0) {
                return Err(SourceError::new(
                    ErrorKind::Other,
                    format!(
                        "exposure {} s; expected a positive number of seconds",
                        e.exposure_s
                    ),
                ));
            }
            if !(e.gain.is_finite() && e.gain > 0.0) {
                return Err(SourceError::new(
                    ErrorKind::Other,
                    format!("gain {}; expected a positive factor", e.gain),
                ));
            }
        }
        let mut s = BracketSchedule {
            entries: [entries[0]; MAX_BRACKET],
            len: entries.len(),
        };
        s.entries[..entries.len()].copy_from_slice(entries);
        Ok(s)
    }

    /// The entries in cycle order.
    pub fn entries(&self) -> &[BracketEntry] {
        &self.entries[..self.len]
    }

    /// Number of exposures in the cycle.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Never true: a schedule has at least one entry (for clippy's `len` convention).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// The geometry and levels of the frames a source delivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameFormat {
    /// Photosites per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Bits per sample (1..=16).
    pub bit_depth: u8,
    /// DN of no light.
    pub black_level: u16,
    /// Saturation DN.
    pub white_level: u16,
    /// The colour filter tile.
    pub cfa: CfaTile,
}

impl FrameFormat {
    /// Checks the levels and size the way [`MosaicView::new`] does.
    pub fn validate(&self) -> Result<(), PipelineError> {
        let probe = [0u16; 1];
        // A 1x1 probe checks bit depth and levels; the size is checked separately below.
        MosaicView::new(
            &probe,
            1,
            1,
            1,
            self.bit_depth,
            self.black_level,
            self.white_level,
        )?;
        if self.width == 0 || self.height == 0 {
            return Err(PipelineError::Geometry {
                field: "size",
                detail: format!(
                    "{}x{}: a frame needs at least one photosite",
                    self.width, self.height
                ),
            });
        }
        Ok(())
    }
}

/// A raw frame buffer owned by the caller: made once (from a source's [`FrameFormat`]),
/// refilled by every [`FrameSource::next_frame`]. Samples are packed row-major (stride =
/// width).
#[derive(Debug, Clone, PartialEq)]
pub struct RawFrameBuf {
    data: Vec<u16>,
    format: FrameFormat,
    bracket_index: u8,
}

impl RawFrameBuf {
    /// A zeroed buffer for frames of `format`. This is the only allocation.
    pub fn new(format: FrameFormat) -> RawFrameBuf {
        RawFrameBuf {
            data: vec![0; format.width * format.height],
            format,
            bracket_index: 0,
        }
    }

    /// The samples, row-major, `width * height` of them.
    pub fn data(&self) -> &[u16] {
        &self.data
    }
    /// The samples for a source to fill. The length is fixed at construction.
    pub fn data_mut(&mut self) -> &mut [u16] {
        &mut self.data
    }
    /// The format of the frame held now.
    pub fn format(&self) -> &FrameFormat {
        &self.format
    }
    /// Photosites per row.
    pub fn width(&self) -> usize {
        self.format.width
    }
    /// Rows.
    pub fn height(&self) -> usize {
        self.format.height
    }
    /// Bits per sample.
    pub fn bit_depth(&self) -> u8 {
        self.format.bit_depth
    }
    /// DN of no light.
    pub fn black_level(&self) -> u16 {
        self.format.black_level
    }
    /// Saturation DN.
    pub fn white_level(&self) -> u16 {
        self.format.white_level
    }
    /// The colour filter tile.
    pub fn cfa(&self) -> CfaTile {
        self.format.cfa
    }
    /// Position of the frame held now in its exposure bracket (0-based).
    pub fn bracket_index(&self) -> u8 {
        self.bracket_index
    }

    /// Sets the levels, tile and bracket position of the frame just written into
    /// [`RawFrameBuf::data_mut`]. The size must stay the buffer's size: a source delivering
    /// another size must fail with a clear error instead.
    pub fn set_frame_fields(
        &mut self,
        format: FrameFormat,
        bracket_index: u8,
    ) -> Result<(), SourceError> {
        self.check_fits(&format)?;
        self.format = format;
        self.bracket_index = bracket_index;
        Ok(())
    }

    /// Fails unless frames of `format` fit this buffer exactly.
    pub fn check_fits(&self, format: &FrameFormat) -> Result<(), SourceError> {
        if format.width * format.height != self.data.len()
            || format.width != self.format.width
            || format.height != self.format.height
        {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!(
                    "frame buffer is {}x{}, the source delivers {}x{}; make the buffer from the \
                     source's format",
                    self.format.width, self.format.height, format.width, format.height
                ),
            ));
        }
        Ok(())
    }

    /// The frame as the pipeline's checked mosaic view.
    pub fn view(&self) -> Result<MosaicView<'_>, PipelineError> {
        MosaicView::new(
            &self.data,
            self.format.width,
            self.format.height,
            self.format.width,
            self.format.bit_depth,
            self.format.black_level,
            self.format.white_level,
        )
    }
}

/// What a source says about the frame it just delivered: the pipeline's metadata plus the
/// bracket position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameInfo {
    /// Sequence number, sensor timestamp, exposure and gain.
    pub meta: FrameMeta,
    /// Position in the exposure bracket (0-based).
    pub bracket_index: u8,
    /// Length of the bracket cycle (1 = fixed exposure).
    pub bracket_count: u8,
}

/// Counters of a stream since it started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamStats {
    /// Whole frames delivered to the caller.
    pub delivered: u64,
    /// Frames lost before reaching the caller (sequence-number gaps, full queues).
    pub dropped: u64,
    /// Frames that arrived damaged and were skipped.
    pub incomplete: u64,
    /// Sequence number of the last frame delivered, if any.
    pub last_sequence: Option<u64>,
    /// Network cameras: buffers the transport filled, whole or not (Aravis' "completed").
    pub transport_completed: u64,
    /// Network cameras: buffers the transport gave up on (missing packets, wrong size, timeout).
    pub transport_failed: u64,
    /// Network cameras: frames that found no free buffer in the pool (the caller fell behind).
    pub transport_underruns: u64,
    /// Network cameras: stream packets that never arrived (after any resend requests).
    pub missing_packets: u64,
    /// Network cameras: stream packets the camera resent on request.
    pub resent_packets: u64,
}

impl StreamStats {
    /// Counts a delivered frame and any sequence gap before it.
    pub fn count_frame(&mut self, sequence: u64) {
        if let Some(last) = self.last_sequence {
            if sequence > last + 1 {
                self.dropped += sequence - last - 1;
            }
        }
        self.last_sequence = Some(sequence);
        self.delivered += 1;
    }
}

/// The error type of a source (embedded-hal's `ErrorType` pattern).
pub trait ErrorType {
    /// The source's error; generic code reads its [`Error::kind`].
    type Error: Error;
}

/// A source of raw frames: a camera, the virtual camera, a recorded clip.
///
/// Calls are made from one thread; settings apply from the next frame on. A source that cannot
/// change a setting returns an [`ErrorKind::Unsupported`] error and keeps working.
pub trait FrameSource: ErrorType {
    /// The frames this source delivers; make the [`RawFrameBuf`] from it.
    fn format(&self) -> FrameFormat;

    /// Fills `buf` with the next whole frame and returns its metadata. Blocks until a frame is
    /// ready (or the backend's timeout: [`ErrorKind::Timeout`]). A damaged frame is skipped
    /// and reported as [`ErrorKind::FrameIncomplete`]; the end of a recording is
    /// [`ErrorKind::EndOfStream`]. Allocates nothing.
    fn next_frame(&mut self, buf: &mut RawFrameBuf) -> Result<FrameInfo, Self::Error>;

    /// Sets one fixed exposure (seconds), replacing any bracket.
    fn set_exposure(&mut self, exposure_s: f64) -> Result<(), Self::Error>;

    /// Sets the analogue gain (linear) of every exposure.
    fn set_gain(&mut self, gain: f64) -> Result<(), Self::Error>;

    /// Cycles through `schedule`, one entry per frame, from the next frame on.
    fn set_bracket(&mut self, schedule: &BracketSchedule) -> Result<(), Self::Error>;

    /// Counters since the stream started.
    fn stats(&self) -> StreamStats;

    /// Tries once to reopen the device after [`ErrorKind::DeviceLost`], keeping its format and
    /// bracket. `Ok(true)`: the stream goes on from the next [`FrameSource::next_frame`];
    /// `Ok(false)`: this source cannot reconnect (the default: files and the virtual camera
    /// never lose a device), so a lost device ends the stream; an error: still gone, the
    /// caller waits (backoff) and tries again, unless the error's kind is neither
    /// [`ErrorKind::DeviceLost`] nor [`ErrorKind::Timeout`] (e.g. the camera came back with
    /// another format), which is final.
    fn reconnect(&mut self) -> Result<bool, Self::Error> {
        Ok(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn format(w: usize, h: usize) -> FrameFormat {
        FrameFormat {
            width: w,
            height: h,
            bit_depth: 12,
            black_level: 64,
            white_level: 4095,
            cfa: CfaTile::default(),
        }
    }

    #[test]
    fn brackets_reject_empty_long_and_nonpositive_schedules() {
        let e = |x: f64| BracketEntry {
            exposure_s: x,
            gain: 1.0,
        };
        assert!(BracketSchedule::new(&[]).is_err());
        assert!(BracketSchedule::new(&[e(0.01); MAX_BRACKET + 1]).is_err());
        assert!(BracketSchedule::new(&[e(0.0)]).is_err());
        assert!(BracketSchedule::new(&[e(f64::NAN)]).is_err());
        let s = BracketSchedule::new(&[e(0.001), e(0.008)]).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s.entries()[1].exposure_s, 0.008);
        let g = BracketSchedule::single(0.01, -1.0).unwrap_err();
        assert!(g.to_string().contains("gain -1"), "{g}");
    }

    #[test]
    fn buffers_refuse_frames_of_another_size() {
        let mut b = RawFrameBuf::new(format(8, 4));
        assert_eq!(b.data().len(), 32);
        assert!(b.set_frame_fields(format(8, 4), 2).is_ok());
        assert_eq!(b.bracket_index(), 2);
        let e = b.set_frame_fields(format(4, 8), 0).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Other);
        assert!(
            e.to_string().contains("8x4") && e.to_string().contains("4x8"),
            "{e}"
        );
        assert_eq!(b.view().unwrap().width(), 8);
    }

    #[test]
    fn stats_count_sequence_gaps_as_drops() {
        let mut s = StreamStats::default();
        for seq in [5, 6, 9, 10, 14] {
            s.count_frame(seq);
        }
        assert_eq!(s.delivered, 5);
        // 7, 8 and 11, 12, 13 are missing.
        assert_eq!(s.dropped, 5);
        assert_eq!(s.last_sequence, Some(14));
    }
}
