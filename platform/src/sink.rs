//! The output side of the hardware boundary: a [`FrameSink`] takes the pipeline's display
//! frames (interleaved 8-bit RGB of one size) to a display, a pipe or a file.
//!
//! The same embedded-hal pattern as [`crate::FrameSource`]: a small trait, an [`ErrorType`] whose
//! error has a [`crate::Error::kind`], caller-owned frames. The implementations live where their
//! dependencies are: the command-line program's Y4M stream, PNG folder, Linux framebuffer and
//! null sinks (`tools/src/sinks.rs`), and the tests' recording sink below. The MCAP recorder
//! takes raw frames and telemetry besides the display frames, so it has its own API
//! ([`crate::recording::ClipWriter`]).

use crate::source::ErrorType;

/// A sink of RGB8 frames of one size, fixed when the sink is made.
pub trait FrameSink: ErrorType {
    /// Writes one frame: interleaved RGB8, `3 * width * height` bytes of the size the sink was
    /// made for (another length is an error, not a panic). Allocates nothing per frame.
    fn write(&mut self, rgb: &[u8]) -> Result<(), Self::Error>;

    /// Flushes and closes; called once after the last frame.
    fn finish(&mut self) -> Result<(), Self::Error>;

    /// Frames written so far.
    fn frames(&self) -> u64;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::source::{ErrorKind, SourceError};

    /// A sink that keeps a checksum of what it was given (the generic user below needs nothing
    /// else).
    struct Checksum {
        len: usize,
        sum: u64,
        frames: u64,
        finished: bool,
    }

    impl ErrorType for Checksum {
        type Error = SourceError;
    }

    impl FrameSink for Checksum {
        fn write(&mut self, rgb: &[u8]) -> Result<(), SourceError> {
            if rgb.len() != self.len || self.finished {
                return Err(SourceError::new(ErrorKind::Other, "wrong frame length"));
            }
            self.sum += rgb.iter().map(|&b| u64::from(b)).sum::<u64>();
            self.frames += 1;
            Ok(())
        }
        fn finish(&mut self) -> Result<(), SourceError> {
            self.finished = true;
            Ok(())
        }
        fn frames(&self) -> u64 {
            self.frames
        }
    }

    /// Generic code sees only the trait: writes `n` frames of value `v`, then finishes.
    fn feed<S: FrameSink>(sink: &mut S, frame: &[u8], n: u64) -> Result<u64, S::Error> {
        for _ in 0..n {
            sink.write(frame)?;
        }
        sink.finish()?;
        Ok(sink.frames())
    }

    #[test]
    fn generic_code_drives_a_sink_and_its_errors_have_kinds() {
        let mut s = Checksum {
            len: 6,
            sum: 0,
            frames: 0,
            finished: false,
        };
        assert_eq!(feed(&mut s, &[1, 2, 3, 4, 5, 6], 3).unwrap(), 3);
        assert_eq!(s.sum, 63);
        // After finish, and with a frame of another size: errors generic code can classify.
        let e = s.write(&[0; 6]).unwrap_err();
        assert_eq!(crate::Error::kind(&e), ErrorKind::Other);
        let mut t = Checksum {
            len: 6,
            sum: 0,
            frames: 0,
            finished: false,
        };
        assert!(feed(&mut t, &[0; 5], 1).is_err());
        assert_eq!(t.frames(), 0);
    }
}
