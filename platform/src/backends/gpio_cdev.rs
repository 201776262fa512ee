//! The Linux GPIO backend (feature `gpio`, crate `gpio-cdev`): [`OutputPin`] and [`EdgeInput`]
//! on lines of a `/dev/gpiochipN` character device.
//!
//! - [`CdevOutput`]: a line requested as an output (for a [`Strobe`](crate::gpio::Strobe)),
//!   optionally active-low (the kernel inverts it).
//! - [`CdevInput`]: a line requested for both edges; [`EdgeInput::wait_edge`] polls the event
//!   file descriptor with the timeout, then reads one kernel event. The kernel stamps events
//!   with `CLOCK_MONOTONIC` (Linux 5.7 and later; older kernels use `CLOCK_REALTIME`, which
//!   would break debouncing across a clock step), and [`EdgeInput::now_ns`] reads the same
//!   clock.
//!
//! Errors: a chip or line that does not exist, or a line another program holds, fails at open
//! with a message naming it; `ENODEV` later (the chip went away) is [`ErrorKind::DeviceLost`].

use crate::gpio::{Edge, EdgeInput, ErrorType, OutputPin};
use crate::source::{ErrorKind, SourceError};
use gpio_cdev::{
    Chip, EventRequestFlags, EventType, LineEventHandle, LineHandle, LineRequestFlags,
};
use std::os::fd::AsRawFd;
use std::path::Path;
use std::time::Duration;

/// The consumer name the kernel shows for our lines (`gpioinfo`).
const CONSUMER: &str = "mesopic";

fn gpio_error(what: &str, e: gpio_cdev::Error) -> SourceError {
    let text = e.to_string();
    // gpio-cdev wraps errno values in its messages; ENODEV means the chip is gone.
    let kind = if text.contains("ENODEV") || text.contains("No such device") {
        ErrorKind::DeviceLost
    } else {
        ErrorKind::Other
    };
    SourceError::new(kind, format!("{what}: {text}"))
}

fn open_line(chip: &Path, offset: u32) -> Result<gpio_cdev::Line, SourceError> {
    if !chip.exists() {
        return Err(SourceError::new(
            ErrorKind::Other,
            format!(
                "GPIO chip {} does not exist (list the chips with `ls /dev/gpiochip*` or \
                 `gpiodetect`)",
                chip.display()
            ),
        ));
    }
    let mut c =
        Chip::new(chip).map_err(|e| gpio_error(&format!("opening {}", chip.display()), e))?;
    let lines = c.num_lines();
    if offset >= lines {
        return Err(SourceError::new(
            ErrorKind::Other,
            format!(
                "{} has lines 0 to {}; no line {offset}",
                chip.display(),
                lines.saturating_sub(1)
            ),
        ));
    }
    c.get_line(offset)
        .map_err(|e| gpio_error(&format!("{} line {offset}", chip.display()), e))
}

/// An output line.
#[derive(Debug)]
pub struct CdevOutput {
    handle: LineHandle,
}

impl CdevOutput {
    /// Requests line `offset` of `chip` as an output, driven low (inactive) now.
    pub fn open(chip: &Path, offset: u32, active_low: bool) -> Result<CdevOutput, SourceError> {
        let line = open_line(chip, offset)?;
        let mut flags = LineRequestFlags::OUTPUT;
        if active_low {
            flags |= LineRequestFlags::ACTIVE_LOW;
        }
        let handle = line.request(flags, 0, CONSUMER).map_err(|e| {
            gpio_error(
                &format!(
                    "{} line {offset} (held by another program?)",
                    chip.display()
                ),
                e,
            )
        })?;
        Ok(CdevOutput { handle })
    }
}

impl ErrorType for CdevOutput {
    type Error = SourceError;
}

impl OutputPin for CdevOutput {
    fn set_level(&mut self, high: bool) -> Result<(), SourceError> {
        self.handle
            .set_value(high as u8)
            .map_err(|e| gpio_error("setting a GPIO line", e))
    }
}

/// An input line with edge events.
#[derive(Debug)]
pub struct CdevInput {
    events: LineEventHandle,
}

impl CdevInput {
    /// Requests line `offset` of `chip` for both edges.
    pub fn open(chip: &Path, offset: u32) -> Result<CdevInput, SourceError> {
        let line = open_line(chip, offset)?;
        let events = line
            .events(
                LineRequestFlags::INPUT,
                EventRequestFlags::BOTH_EDGES,
                CONSUMER,
            )
            .map_err(|e| {
                gpio_error(
                    &format!(
                        "{} line {offset} (held by another program?)",
                        chip.display()
                    ),
                    e,
                )
            })?;
        Ok(CdevInput { events })
    }
}

impl ErrorType for CdevInput {
    type Error = SourceError;
}

impl EdgeInput for CdevInput {
    fn wait_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, SourceError> {
        let mut pfd = libc::pollfd {
            fd: self.events.file().as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
        // SAFETY: one valid pollfd, its count 1.
        let n = unsafe { libc::poll(&mut pfd, 1, ms) };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                return Ok(None);
            }
            return Err(SourceError::new(
                ErrorKind::Other,
                format!("polling a GPIO line: {e}"),
            ));
        }
        if n == 0 {
            return Ok(None);
        }
        if pfd.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0 {
            return Err(SourceError::new(
                ErrorKind::DeviceLost,
                "GPIO line: the chip went away",
            ));
        }
        let ev = self
            .events
            .get_event()
            .map_err(|e| gpio_error("reading a GPIO event", e))?;
        Ok(Some(Edge {
            level: ev.event_type() == EventType::RisingEdge,
            timestamp_ns: ev.timestamp(),
        }))
    }

    fn level(&mut self) -> Result<bool, SourceError> {
        self.events
            .get_value()
            .map(|v| v != 0)
            .map_err(|e| gpio_error("reading a GPIO line", e))
    }

    fn now_ns(&self) -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes one timespec; CLOCK_MONOTONIC always exists on Linux.
        unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_chip_is_a_clear_error() {
        let e = CdevOutput::open(Path::new("/dev/gpiochip-none"), 3, false).unwrap_err();
        assert_eq!(crate::Error::kind(&e), ErrorKind::Other);
        assert!(e.to_string().contains("does not exist"), "{e}");
        assert!(CdevInput::open(Path::new("/dev/gpiochip-none"), 0).is_err());
    }
}
