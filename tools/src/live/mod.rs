//! The live loop of `mesopic run` and `mesopic record`: a capture thread fills the slots of a
//! [`ring::FrameRing`] from a [`FrameSource`], the calling thread consumes them (the pipeline
//! and its sinks, or the clip writer), and the slots go back to the capture thread. Nothing is
//! allocated per frame: the slots, the latency histogram and the auto-bracket histogram are
//! made before the first frame.
//!
//! - Pacing: a camera paces itself; the virtual camera is paced here to its frame rate
//!   ([`Pacing::Realtime`]), so that it behaves like a camera; a clip can be read as fast as the
//!   consumer goes ([`Pacing::Fast`], nothing dropped).
//! - When the consumer falls behind a paced source, the capture thread takes back the oldest
//!   queued frame and counts it dropped ([`ring::Overflow::DropOldest`]): latency stays bounded
//!   by the number of slots instead of growing.
//! - SIGINT / SIGTERM ([`signals`]) stop the capture between two frames; the consumer drains
//!   what was queued, so every frame captured before the signal is consumed (and recorded), and
//!   the caller finishes its sinks and clip.
//! - `--bracket auto`: after each frame the capture thread measures it
//!   ([`FrameStatistics`]), feeds the [`AutoBracket`] controller and, at the end of a bracket
//!   cycle, programs the source with the controller's schedule when it changed.
//! - [`config`]: the `--config RUN.toml` file.
//! - [`buttons`]: the GPIO buttons of `mesopic run` (record, reset, mode), polled once per
//!   processed frame; [`clips`]: the recordings they start and stop; [`strobe`]: a GPIO
//!   output pulsed by the capture thread before each frame request.

pub mod buttons;
pub mod clips;
pub mod config;
pub mod ring;
pub mod signals;
pub mod strobe;

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use mesopic_platform::exposure_control::{AutoBracket, FrameStatistics};
use mesopic_platform::{
    BracketSchedule, ErrorKind, FrameInfo, FrameSource, RawFrameBuf, SourceError,
};

use crate::error::CmdError;
use ring::{FrameRing, Overflow, Slot};

/// A source the capture thread can own for the run.
pub type LiveSource = Box<dyn FrameSource<Error = SourceError> + Send>;

/// How frames are taken from the source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// The source blocks until its next frame (a camera); drops when the consumer is behind.
    /// Used by the camera backends' arms of `open_source`.
    #[allow(dead_code)]
    SelfPaced,
    /// The capture thread waits for frame `n` until `n / fps` s after the first; drops when
    /// the consumer is behind.
    Realtime(f64),
    /// As fast as the consumer takes them; nothing dropped (a file).
    Fast,
}

impl Pacing {
    /// The ring's policy for this pacing.
    pub fn overflow(self) -> Overflow {
        match self {
            Pacing::Fast => Overflow::Wait,
            Pacing::SelfPaced | Pacing::Realtime(_) => Overflow::DropOldest,
        }
    }
}

/// The auto-bracket controller and its measurement buffer.
pub struct AutoExposure {
    pub controller: AutoBracket,
    pub stats: FrameStatistics,
    /// The bracket the source runs now (set by [`AutoExposure::start`]).
    running: Option<BracketSchedule>,
}

impl AutoExposure {
    /// A controller and its histogram for frames up to `white_level`.
    pub fn new(controller: AutoBracket, white_level: u16) -> AutoExposure {
        let stats = FrameStatistics::new(white_level, controller.config());
        AutoExposure {
            controller,
            stats,
            running: None,
        }
    }

    /// Programs the controller's first bracket into `src` (before its first frame).
    pub fn start<S: FrameSource + ?Sized>(&mut self, src: &mut S) -> Result<(), S::Error> {
        let first = *self.controller.schedule();
        src.set_bracket(&first)?;
        self.running = Some(first);
        Ok(())
    }

    /// Feeds the frame just delivered to the controller and, at the end of a bracket cycle,
    /// programs `src` with the controller's bracket if it changed. True if it did. Allocates
    /// nothing here (the source's `set_bracket` may, on a change).
    pub fn after_frame<S: FrameSource + ?Sized>(
        &mut self,
        src: &mut S,
        buf: &RawFrameBuf,
        info: &FrameInfo,
    ) -> Result<bool, S::Error> {
        let f = buf.format();
        let m = info.meta;
        let s = self.stats.measure(
            buf.data(),
            f.width,
            f.black_level,
            f.white_level,
            m.exposure_s,
            m.analogue_gain,
        );
        self.controller
            .observe(&s, info.bracket_index, info.bracket_count);
        let cycle_end = info.bracket_index + 1 >= info.bracket_count;
        let want = *self.controller.schedule();
        if cycle_end && self.running != Some(want) {
            src.set_bracket(&want)?;
            self.running = Some(want);
            return Ok(true);
        }
        Ok(false)
    }

    /// The bracket the source runs now.
    pub fn running(&self) -> Option<BracketSchedule> {
        self.running
    }
}

/// What the capture thread is asked to do.
pub struct CaptureSettings {
    /// Stop after this many frames from the source.
    pub frames: u64,
    pub pacing: Pacing,
    pub auto: Option<AutoExposure>,
    /// `--strobe`: pulsed before each frame request.
    pub strobe: Option<Box<dyn strobe::FrameStrobe>>,
}

/// Why the capture stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// `--frames` reached.
    Frames,
    /// The source ended (a clip's last frame).
    EndOfStream,
    /// SIGINT or SIGTERM.
    Signal(&'static str),
    /// The consumer stopped on an error.
    Consumer,
}

impl Ended {
    /// A short name for the summary.
    pub fn name(self) -> &'static str {
        match self {
            Ended::Frames => "frames",
            Ended::EndOfStream => "end of stream",
            Ended::Signal(s) => s,
            Ended::Consumer => "error",
        }
    }
}

/// What the capture thread did.
#[derive(Debug, Clone)]
pub struct CaptureReport {
    /// Frames the source delivered and were queued.
    pub captured: u64,
    /// Damaged frames and timeouts the source reported (skipped).
    pub skipped: u64,
    /// Frames the source itself lost (sequence gaps).
    pub source_dropped: u64,
    pub ended: Ended,
    /// Times the auto-bracket controller reprogrammed the source.
    pub bracket_changes: u64,
    /// The bracket running at the end (auto only).
    pub last_bracket: Option<BracketSchedule>,
    /// A warning from the source (e.g. a truncated clip).
    pub warning: Option<String>,
    /// Times the source was lost and came back ([`FrameSource::reconnect`]).
    pub reconnects: u64,
    /// Strobe pulses started and frame requests it skipped (`--strobe` only).
    pub strobe: Option<(u64, u64)>,
}

/// Counters the consumer can read while the capture runs (for status lines).
#[derive(Debug, Default)]
pub struct LiveCounters {
    pub captured: AtomicU64,
}

/// Longest sleep between two checks of the stop flag while pacing: the delay a Ctrl-C can
/// take to be noticed on a slow frame rate.
const PACE_POLL: Duration = Duration::from_millis(50);

/// Runs the capture thread over `src` and calls `consume` on every frame it queues, in order,
/// on this thread, until the capture ends and the queue is drained. A consumer error stops the
/// capture and is returned; so is a capture error (device lost, bad bracket).
pub fn run(
    src: &mut LiveSource,
    ring: &FrameRing,
    mut settings: CaptureSettings,
    counters: &LiveCounters,
    mut consume: impl FnMut(&Slot) -> Result<(), CmdError>,
) -> Result<CaptureReport, CmdError> {
    std::thread::scope(|scope| {
        let capture = scope.spawn(move || {
            let r = capture_loop(src, ring, &mut settings, counters);
            ring.close();
            r
        });
        let mut failure = None;
        while let Some(slot) = ring.pop() {
            let r = consume(&slot);
            ring.recycle(slot);
            if let Err(e) = r {
                failure = Some(e);
                ring.abort();
                break;
            }
        }
        let report = capture
            .join()
            .map_err(|_| CmdError::Runtime("the capture thread panicked".into()))?;
        match (failure, report) {
            (Some(e), _) => Err(e),
            (None, r) => r,
        }
    })
}

fn capture_loop(
    src: &mut LiveSource,
    ring: &FrameRing,
    settings: &mut CaptureSettings,
    counters: &LiveCounters,
) -> Result<CaptureReport, CmdError> {
    let mut report = CaptureReport {
        captured: 0,
        skipped: 0,
        source_dropped: 0,
        ended: Ended::Frames,
        bracket_changes: 0,
        last_bracket: None,
        warning: None,
        reconnects: 0,
        strobe: None,
    };
    // The frame delivered last (the strobe predicts the next one's exposure from it).
    let mut last_info: Option<FrameInfo> = None;
    if let Some(a) = settings.auto.as_mut() {
        a.start(src.as_mut())
            .map_err(|e| CmdError::Runtime(format!("auto bracket: {e}")))?;
        report.last_bracket = a.running();
    }
    let start = Instant::now();
    // Frames attempted (for pacing): skipped frames take their slot in time too.
    let mut attempts = 0u64;
    while report.captured < settings.frames {
        if let Some(sig) = signals::received() {
            report.ended = Ended::Signal(sig);
            break;
        }
        if let Pacing::Realtime(fps) = settings.pacing {
            let due = start + Duration::from_secs_f64(attempts as f64 / fps);
            let mut stopped = false;
            loop {
                let now = Instant::now();
                if now >= due {
                    break;
                }
                if signals::stop_requested() {
                    stopped = true;
                    break;
                }
                std::thread::sleep((due - now).min(PACE_POLL));
            }
            if stopped {
                continue; // The check at the top of the loop ends the capture.
            }
        }
        attempts += 1;
        let Some(mut slot) = ring.acquire() else {
            report.ended = Ended::Consumer;
            break;
        };
        if let Some(s) = settings.strobe.as_mut() {
            s.frame(last_info.as_ref());
        }
        match src.next_frame(&mut slot.buf) {
            Ok(info) => {
                slot.info = info;
                slot.captured = Instant::now();
                last_info = Some(info);
            }
            Err(e) => {
                ring.give_back(slot);
                match mesopic_platform::Error::kind(&e) {
                    ErrorKind::EndOfStream => {
                        if e.to_string().contains("truncated") {
                            report.warning = Some(e.to_string());
                        }
                        report.ended = Ended::EndOfStream;
                        break;
                    }
                    ErrorKind::FrameIncomplete | ErrorKind::Timeout => {
                        report.skipped += 1;
                        continue;
                    }
                    ErrorKind::DeviceLost => match reconnect(src, &e)? {
                        Some(()) => {
                            report.reconnects += 1;
                            continue;
                        }
                        None => {
                            report.ended = Ended::Signal(signals::received().unwrap_or("a signal"));
                            break;
                        }
                    },
                    _ => return Err(CmdError::Runtime(format!("source: {e}"))),
                }
            }
        }
        if let Some(a) = settings.auto.as_mut() {
            let changed = a
                .after_frame(src.as_mut(), &slot.buf, &slot.info)
                .map_err(|e| CmdError::Runtime(format!("auto bracket: {e}")))?;
            if changed {
                report.last_bracket = a.running();
                report.bracket_changes += 1;
            }
        }
        ring.push(slot);
        report.captured += 1;
        counters.captured.store(report.captured, Ordering::Relaxed);
    }
    report.source_dropped = src.stats().dropped;
    // The last request may still be pending on the strobe's thread: finish it first, so the
    // counts are the run's.
    report.strobe = settings.strobe.as_mut().map(|s| {
        s.finish();
        s.counts()
    });
    Ok(report)
}

/// First wait before trying to reopen a lost device: a camera that merely rebooted or a
/// cable re-plugged comes back within a second or two.
const RECONNECT_FIRST: Duration = Duration::from_millis(250);
/// Longest wait between two attempts: gentle on a dead link, and still back within seconds of
/// the camera's return.
const RECONNECT_MAX: Duration = Duration::from_secs(8);

/// After [`ErrorKind::DeviceLost`]: tries [`FrameSource::reconnect`] with a doubling backoff,
/// printing a status line per attempt, until the device is back (`Some`) or a signal stops the
/// run (`None`). Meanwhile the consumer holds the last frame on the display (nothing new is
/// queued). A source that cannot reconnect, or a final error (the camera came back with
/// another format), is a runtime error.
fn reconnect(src: &mut LiveSource, lost: &SourceError) -> Result<Option<()>, CmdError> {
    let t0 = Instant::now();
    let mut wait = RECONNECT_FIRST;
    let mut attempt = 0u32;
    eprintln!("mesopic: source lost: {lost}; holding the last frame, reconnecting");
    loop {
        let due = Instant::now() + wait;
        while Instant::now() < due {
            if signals::stop_requested() {
                return Ok(None);
            }
            std::thread::sleep(PACE_POLL);
        }
        attempt += 1;
        match src.reconnect() {
            Ok(true) => {
                eprintln!(
                    "mesopic: source back after {:.1} s ({attempt} attempts)",
                    t0.elapsed().as_secs_f64()
                );
                return Ok(Some(()));
            }
            Ok(false) => {
                return Err(CmdError::Runtime(format!(
                    "source: {lost} (this source cannot reconnect)"
                )))
            }
            Err(e) => match mesopic_platform::Error::kind(&e) {
                ErrorKind::DeviceLost | ErrorKind::Timeout => eprintln!(
                    "mesopic: source still lost after {:.1} s (attempt {attempt}: {e}); next \
                     try in {:.1} s",
                    t0.elapsed().as_secs_f64(),
                    (wait * 2).min(RECONNECT_MAX).as_secs_f64()
                ),
                _ => return Err(CmdError::Runtime(format!("source: reconnecting: {e}"))),
            },
        }
        wait = (wait * 2).min(RECONNECT_MAX);
    }
}

/// Latency from capture to display: a histogram of 0.1 ms bins up to [`LATENCY_RANGE_MS`]
/// (made once), plus the mean and maximum, overall and since the last status line.
pub struct Latency {
    bins: Vec<u32>,
    n: u64,
    sum_ms: f64,
    max_ms: f64,
    window_n: u64,
    window_sum_ms: f64,
    window_max_ms: f64,
}

/// Largest latency the histogram resolves, ms: 10 s; anything slower is one overflow bin.
const LATENCY_RANGE_MS: f64 = 10_000.0;

/// Histogram bins per ms: 0.1 ms resolution, finer than the scheduler's jitter.
const LATENCY_BINS_PER_MS: f64 = 10.0;

impl Default for Latency {
    fn default() -> Self {
        Self::new()
    }
}

impl Latency {
    pub fn new() -> Latency {
        Latency {
            bins: vec![0; (LATENCY_RANGE_MS * LATENCY_BINS_PER_MS) as usize + 1],
            n: 0,
            sum_ms: 0.0,
            max_ms: 0.0,
            window_n: 0,
            window_sum_ms: 0.0,
            window_max_ms: 0.0,
        }
    }

    /// Adds one frame's latency.
    pub fn add(&mut self, d: Duration) {
        let ms = d.as_secs_f64() * 1e3;
        let bin = ((ms * LATENCY_BINS_PER_MS) as usize).min(self.bins.len() - 1);
        self.bins[bin] += 1;
        self.n += 1;
        self.sum_ms += ms;
        self.max_ms = self.max_ms.max(ms);
        self.window_n += 1;
        self.window_sum_ms += ms;
        self.window_max_ms = self.window_max_ms.max(ms);
    }

    /// The `q` quantile over every frame, ms (the bin's upper edge; NaN before any frame).
    pub fn quantile_ms(&self, q: f64) -> f64 {
        if self.n == 0 {
            return f64::NAN;
        }
        let want = (q * self.n as f64).ceil().max(1.0) as u64;
        let mut acc = 0u64;
        for (i, &c) in self.bins.iter().enumerate() {
            acc += u64::from(c);
            if acc >= want {
                if i + 1 == self.bins.len() {
                    // The overflow bin: only the maximum is known.
                    return self.max_ms;
                }
                return ((i + 1) as f64 / LATENCY_BINS_PER_MS).min(self.max_ms);
            }
        }
        self.max_ms
    }

    /// Mean and maximum over every frame, ms.
    pub fn mean_max_ms(&self) -> (f64, f64) {
        (self.sum_ms / self.n.max(1) as f64, self.max_ms)
    }

    /// Mean and maximum since the last call, ms; starts a new window.
    pub fn take_window(&mut self) -> (f64, f64) {
        let r = (
            self.window_sum_ms / self.window_n.max(1) as f64,
            self.window_max_ms,
        );
        self.window_n = 0;
        self.window_sum_ms = 0.0;
        self.window_max_ms = 0.0;
        r
    }
}

/// Frames consumed before allocations are counted: the pipeline is built on the first frame
/// and the auto bracket settles within a few; 10 frames covers both on a steady scene.
pub const ALLOC_WARMUP_FRAMES: u64 = 10;

/// Allocations per consumed frame after [`ALLOC_WARMUP_FRAMES`], on every thread (the counting
/// global allocator of `main.rs`). Status lines (a few allocations a second) are included.
#[derive(Debug, Default)]
pub struct AllocMeter {
    at_warmup: Option<u64>,
    frames_after: u64,
}

impl AllocMeter {
    /// Call once per consumed frame, with the count of frames consumed so far.
    pub fn frame(&mut self, consumed: u64) {
        if consumed == ALLOC_WARMUP_FRAMES {
            self.at_warmup = Some(mesopic_pipeline::alloc_count::allocations());
        } else if consumed > ALLOC_WARMUP_FRAMES {
            self.frames_after += 1;
        }
    }

    /// Allocations per frame since the warm-up (`None` for a run shorter than it).
    pub fn per_frame(&self) -> Option<f64> {
        let a = self.at_warmup?;
        (self.frames_after > 0).then(|| {
            (mesopic_pipeline::alloc_count::allocations() - a) as f64 / self.frames_after as f64
        })
    }
}

/// Time between status lines: cli.md's once-per-second status line of the live commands.
pub const STATUS_EVERY: Duration = Duration::from_secs(1);

/// Times the once-per-second status line.
pub struct StatusClock {
    start: Instant,
    last: Instant,
    frames_at_last: u64,
}

impl Default for StatusClock {
    fn default() -> Self {
        Self::new()
    }
}

impl StatusClock {
    pub fn new() -> StatusClock {
        let now = Instant::now();
        StatusClock {
            start: now,
            last: now,
            frames_at_last: 0,
        }
    }

    /// If a status line is due: (seconds since the start, frames per second since the last
    /// line) for `frames` consumed so far.
    pub fn due(&mut self, frames: u64) -> Option<(f64, f64)> {
        let dt = self.last.elapsed();
        if dt < STATUS_EVERY {
            return None;
        }
        let fps = (frames - self.frames_at_last) as f64 / dt.as_secs_f64();
        self.last = Instant::now();
        self.frames_at_last = frames;
        Some((self.start.elapsed().as_secs_f64(), fps))
    }

    /// Seconds since the start.
    pub fn elapsed_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_quantiles_known_answers() {
        let mut l = Latency::new();
        for ms in 1..=100 {
            l.add(Duration::from_micros(ms * 1000 - 50));
        }
        // 100 values 0.95, 1.95, ... 99.95 ms: the median is the 50th, in the bin 49.9..50.0.
        assert!(
            (l.quantile_ms(0.5) - 50.0).abs() < 0.11,
            "{}",
            l.quantile_ms(0.5)
        );
        assert!((l.quantile_ms(1.0) - 99.95).abs() < 1e-9);
        let (mean, max) = l.mean_max_ms();
        assert!((mean - 50.45).abs() < 1e-9 && (max - 99.95).abs() < 1e-9);
        assert_eq!(l.take_window().1, max);
        assert_eq!(l.take_window(), (0.0, 0.0));
        l.add(Duration::from_secs(30));
        assert_eq!(l.quantile_ms(1.0), 30_000.0);
    }
}
