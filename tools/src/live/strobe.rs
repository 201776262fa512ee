//! The strobe output of `mesopic run` and `mesopic record` (`--strobe LINE` on `--gpio-chip`):
//! the platform's [`Strobe`] pulses a GPIO output once per frame, for an IR illuminator (on
//! for the exposure plus a lead time, capped at a duty cycle) or as a sync pulse of fixed
//! width (`--strobe-mode`).
//!
//! The capture thread calls [`FrameStrobe::frame`] just before it asks the source for the next
//! frame, with the exposure that frame will have: the bracket entry at the next index, as the
//! source delivered it one cycle ago (before the first cycle is known, a whole frame
//! interval, which the duty cap bounds). A strobe thread owns the line: it raises it at once
//! and lowers it when the pulse ends, so the capture thread never waits on the pulse. The
//! handover is a one-slot channel: a frame requested while the last pulse is still being
//! served is counted and skipped, never queued (no allocation, no latency).
//!
//! The timing is software timing, at the frame request: right for the virtual camera and for
//! a camera triggered per frame (the Aravis backend's software trigger follows the request
//! within the lead time); a free-running camera should drive an illuminator from its own
//! hardware strobe output instead. A line that fails (the chip unplugged) stops the strobe
//! with a warning; the capture goes on.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use clap::Args;
use mesopic_platform::gpio::{OutputPin, Strobe, StrobeMode};
use mesopic_platform::{FrameInfo, MAX_BRACKET};

use super::buttons::{not_built, parse_line, ChipArgs, DEFAULT_CHIP};
use super::config::{Kind, Resolver};
use crate::error::CmdError;

/// The strobe options of `run` and `record`.
#[derive(Debug, Clone, Default, Args)]
pub struct StrobeArgs {
    /// GPIO output line (offset on --gpio-chip) pulsed once per frame: an IR illuminator or a
    /// sync output (--strobe-mode). Needs a binary built with the cargo feature `gpio`.
    #[arg(long, value_name = "LINE", allow_hyphen_values = true)]
    pub strobe: Option<String>,
    /// illuminator[:LEAD_MS[:MAX_DUTY]]: high from LEAD_MS before each exposure to its end,
    /// never longer than MAX_DUTY of the frame interval; sync[:WIDTH_US]: a pulse of WIDTH_US
    /// at each frame. [default: illuminator:1:0.5]
    #[arg(long, value_name = "MODE")]
    pub strobe_mode: Option<String>,
    /// The strobe line is active low (the kernel inverts it).
    #[arg(long)]
    pub strobe_active_low: bool,
}

/// Config keys of [`StrobeArgs`].
pub const STROBE_KEYS: &[(&str, Kind)] = &[
    ("strobe", Kind::Int),
    ("strobe_mode", Kind::Str),
    ("strobe_active_low", Kind::Bool),
];

/// Default illuminator lead: LED drivers reach full current within tens of microseconds to a
/// millisecond; 1 ms covers the slow ones.
const DEFAULT_LEAD_MS: f64 = 1.0;
/// Default duty cap: IR LEDs pulsed at up to 50% take about twice their continuous current,
/// the usual datasheet rating for pulsed operation.
const DEFAULT_MAX_DUTY: f64 = 0.5;
/// Default sync pulse: 100 us, long enough for any trigger input, short against any frame.
const DEFAULT_SYNC_US: f64 = 100.0;
/// Longest lead: a second ahead is no longer a lead but a light left on.
const MAX_LEAD_MS: f64 = 1000.0;

/// Parses `--strobe-mode`.
pub fn parse_mode(text: &str) -> Result<StrobeMode, CmdError> {
    let bad = |why: &str| {
        CmdError::Usage(format!(
            "--strobe-mode {text:?}: {why}; expected illuminator[:LEAD_MS[:MAX_DUTY]] or \
             sync[:WIDTH_US]"
        ))
    };
    let mut parts = text.trim().split(':');
    let num = |p: Option<&str>, default: f64, name: &str| -> Result<f64, CmdError> {
        match p {
            None => Ok(default),
            Some(s) => s
                .trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(|| bad(&format!("{name} {s:?} is not a number >= 0"))),
        }
    };
    let mode = match parts.next() {
        Some("illuminator") => {
            let lead = num(parts.next(), DEFAULT_LEAD_MS, "LEAD_MS")?;
            if lead > MAX_LEAD_MS {
                return Err(bad(&format!("LEAD_MS {lead} is over {MAX_LEAD_MS}")));
            }
            let max_duty = num(parts.next(), DEFAULT_MAX_DUTY, "MAX_DUTY")?;
            StrobeMode::Illuminator {
                lead: Duration::from_secs_f64(lead * 1e-3),
                max_duty,
            }
        }
        Some("sync") => StrobeMode::Sync {
            width: Duration::from_secs_f64(num(parts.next(), DEFAULT_SYNC_US, "WIDTH_US")? * 1e-6),
        },
        _ => return Err(bad("unknown mode")),
    };
    if parts.next().is_some() {
        return Err(bad("too many fields"));
    }
    mode.validate().map_err(|e| bad(e.message()))?;
    Ok(mode)
}

/// The strobe asked for by the flags and the config.
#[derive(Debug, Clone, PartialEq)]
pub struct StrobeConfig {
    pub chip: std::path::PathBuf,
    pub line: u32,
    pub mode: StrobeMode,
    pub active_low: bool,
}

impl StrobeConfig {
    /// Resolves the strobe options; `None` without `--strobe`. In a binary without the `gpio`
    /// feature `--strobe` is a usage error naming the feature.
    pub fn resolve(
        chip: &ChipArgs,
        a: &StrobeArgs,
        r: &Resolver,
    ) -> Result<Option<StrobeConfig>, CmdError> {
        let Some(line) = r.get(a.strobe.as_deref(), "strobe", None) else {
            return Ok(None);
        };
        if !cfg!(feature = "gpio") {
            return Err(line
                .parse(|_| -> Result<(), CmdError> { Err(not_built("--strobe")) })
                .unwrap_err());
        }
        let line = line.parse(|t| parse_line("--strobe", t))?;
        let mode = r
            .value(a.strobe_mode.as_deref(), "strobe_mode", "illuminator")
            .parse(parse_mode)?;
        Ok(Some(StrobeConfig {
            chip: r
                .value(chip.gpio_chip.as_deref(), "gpio_chip", DEFAULT_CHIP)
                .value
                .into(),
            line,
            mode,
            active_low: r.switch(a.strobe_active_low, "strobe_active_low"),
        }))
    }
}

/// What the capture thread drives: one call per frame requested.
pub trait FrameStrobe: Send {
    /// A frame is about to be requested; `last` is the frame delivered before it, if any.
    fn frame(&mut self, last: Option<&FrameInfo>);
    /// Pulses started, and requests skipped (a pulse still on, or the line failed).
    fn counts(&self) -> (u64, u64);
    /// No more frames: serves the request still pending, so [`FrameStrobe::counts`] is final.
    fn finish(&mut self);
}

// Without the `gpio` feature only the tests drive a strobe (on a test pin).
#[cfg_attr(not(feature = "gpio"), allow(dead_code))]
struct Shared {
    pulses: AtomicU64,
    failure: Mutex<Option<String>>,
}

/// A [`Strobe`] on its own thread (see the module docs).
#[cfg_attr(not(feature = "gpio"), allow(dead_code))]
pub struct StrobeThread {
    tx: Option<SyncSender<(f64, f64)>>,
    thread: Option<std::thread::JoinHandle<()>>,
    shared: Arc<Shared>,
    interval_s: f64,
    /// Exposure of each bracket index, as last delivered.
    exposures: [Option<f64>; MAX_BRACKET],
    skipped: u64,
    warned: bool,
}

#[cfg_attr(not(feature = "gpio"), allow(dead_code))]
impl StrobeThread {
    /// Starts the thread for `pin` pulsed in `mode`, frames `interval_s` apart.
    pub fn start<O: OutputPin + Send + 'static>(
        pin: O,
        mode: StrobeMode,
        interval_s: f64,
    ) -> Result<StrobeThread, CmdError> {
        let mut strobe =
            Strobe::new(pin, mode).map_err(|e| CmdError::Usage(format!("--strobe: {e}")))?;
        let shared = Arc::new(Shared {
            pulses: AtomicU64::new(0),
            failure: Mutex::new(None),
        });
        // One request in flight at most: a second one while a pulse is served is skipped.
        let (tx, rx) = sync_channel::<(f64, f64)>(1);
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("mesopic-strobe".into())
            .spawn(move || {
                let t0 = Instant::now();
                let now = || t0.elapsed().as_nanos() as u64;
                let mut serve = |exposure_s: f64, interval_s: f64| -> Result<(), String> {
                    let until = strobe
                        .begin(now(), exposure_s, interval_s)
                        .map_err(|e| e.to_string())?;
                    s.pulses.store(strobe.pulses(), Ordering::Relaxed);
                    loop {
                        let n = now();
                        if strobe.poll(n).map_err(|e| e.to_string())? {
                            return Ok(());
                        }
                        std::thread::sleep(Duration::from_nanos(until.saturating_sub(n)));
                    }
                };
                while let Ok((e, i)) = rx.recv() {
                    if let Err(m) = serve(e, i) {
                        *s.failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(m);
                        return;
                    }
                }
            })
            .map_err(|e| CmdError::Runtime(format!("--strobe: cannot start its thread: {e}")))?;
        Ok(StrobeThread {
            tx: Some(tx),
            thread: Some(thread),
            shared,
            interval_s,
            exposures: [None; MAX_BRACKET],
            skipped: 0,
            warned: false,
        })
    }
}

impl FrameStrobe for StrobeThread {
    fn frame(&mut self, last: Option<&FrameInfo>) {
        let mut next = 0;
        if let Some(info) = last {
            let i = usize::from(info.bracket_index).min(MAX_BRACKET - 1);
            self.exposures[i] = Some(info.meta.exposure_s);
            next = (i + 1) % usize::from(info.bracket_count.max(1)).min(MAX_BRACKET);
        }
        // Unknown yet: a whole interval, which the duty cap bounds.
        let exposure = self.exposures[next].unwrap_or(self.interval_s);
        let Some(tx) = &self.tx else {
            self.skipped += 1;
            return;
        };
        match tx.try_send((exposure, self.interval_s)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => self.skipped += 1,
            Err(TrySendError::Disconnected(_)) => {
                self.skipped += 1;
                if !self.warned {
                    self.warned = true;
                    let why = self
                        .shared
                        .failure
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .clone()
                        .unwrap_or_else(|| "its thread stopped".into());
                    eprintln!("mesopic: strobe stopped: {why}; the capture goes on");
                }
                self.tx = None;
            }
        }
    }

    fn counts(&self) -> (u64, u64) {
        (self.shared.pulses.load(Ordering::Relaxed), self.skipped)
    }

    fn finish(&mut self) {
        // Closing the channel ends the thread after the pulse it serves (and the one queued).
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for StrobeThread {
    fn drop(&mut self) {
        self.finish();
    }
}

/// Opens the strobe line of `cfg` (the `gpio` backend) on a thread, for frames `interval_s`
/// apart. A chip or line that does not exist or is held is a usage error naming it.
pub fn open(cfg: &StrobeConfig, interval_s: f64) -> Result<Box<dyn FrameStrobe>, CmdError> {
    #[cfg(feature = "gpio")]
    {
        use mesopic_platform::backends::gpio_cdev::CdevOutput;
        use mesopic_platform::Error as _;
        let pin = CdevOutput::open(&cfg.chip, cfg.line, cfg.active_low).map_err(|e| {
            let m = format!("--strobe {}: {e}", cfg.line);
            match e.kind() {
                mesopic_platform::ErrorKind::DeviceLost => CmdError::Runtime(m),
                _ => CmdError::Usage(m),
            }
        })?;
        Ok(Box::new(StrobeThread::start(pin, cfg.mode, interval_s)?))
    }
    #[cfg(not(feature = "gpio"))]
    {
        let _ = (cfg, interval_s);
        Err(not_built("--strobe"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::live::ring::FrameRing;
    use crate::live::{CaptureSettings, LiveCounters, LiveSource, Pacing};
    use mesopic_platform::gpio::ErrorType;
    use mesopic_platform::virtual_camera::scenario::Scenario;
    use mesopic_platform::virtual_camera::{ExposureMode, VirtualCamera, VirtualCameraConfig};
    use mesopic_platform::{BracketEntry, BracketSchedule, SourceError};

    /// An output line that logs its levels with the time (shareable across threads, unlike
    /// the platform's `FakeOutput`).
    struct LogPin(Arc<Mutex<Vec<(Instant, bool)>>>);
    impl ErrorType for LogPin {
        type Error = SourceError;
    }
    impl OutputPin for LogPin {
        fn set_level(&mut self, high: bool) -> Result<(), SourceError> {
            self.0.lock().unwrap().push((Instant::now(), high));
            Ok(())
        }
    }

    #[test]
    fn modes_parse_or_explain() {
        assert_eq!(
            parse_mode("illuminator").unwrap(),
            StrobeMode::Illuminator {
                lead: Duration::from_millis(1),
                max_duty: 0.5
            }
        );
        assert_eq!(
            parse_mode("illuminator:0.25:0.8").unwrap(),
            StrobeMode::Illuminator {
                lead: Duration::from_micros(250),
                max_duty: 0.8
            }
        );
        assert_eq!(
            parse_mode("sync:50").unwrap(),
            StrobeMode::Sync {
                width: Duration::from_micros(50)
            }
        );
        for bad in [
            "",
            "ir",
            "illuminator:x",
            "illuminator:1:1.5",
            "sync:0",
            "sync:1:2",
        ] {
            let e = parse_mode(bad).unwrap_err();
            assert_eq!(e.exit_code(), 2, "{bad}");
            assert!(e.to_string().starts_with("--strobe-mode"), "{e}");
        }
    }

    #[test]
    fn the_capture_loop_pulses_each_frame_for_its_exposure() {
        // 10 fps (100 ms frames), a bracket of 2 and 8 ms, a 1 ms lead, at most 50% on: the
        // longest pulse leaves 50 ms before the next request, room for a loaded machine (or
        // qemu) to wake the strobe's thread late without a request finding it still busy.
        let entries = [0.002, 0.008].map(|e| BracketEntry {
            exposure_s: e,
            gain: 1.0,
        });
        let config = VirtualCameraConfig {
            exposure: ExposureMode::Fixed(BracketSchedule::new(&entries).unwrap()),
            width: 32,
            height: 16,
            fps: 10.0,
            ..VirtualCameraConfig::new(Scenario::Moonlight)
        };
        let mut src: LiveSource = Box::new(VirtualCamera::new(config).unwrap());
        let mode = StrobeMode::Illuminator {
            lead: Duration::from_millis(1),
            max_duty: 0.5,
        };
        let log = Arc::new(Mutex::new(Vec::new()));
        let strobe = StrobeThread::start(LogPin(log.clone()), mode, 0.1).unwrap();
        let ring = FrameRing::new(src.format(), 2, Pacing::Realtime(10.0).overflow());
        let settings = CaptureSettings {
            frames: 8,
            pacing: Pacing::Realtime(10.0),
            auto: None,
            strobe: Some(Box::new(strobe)),
        };
        let counters = LiveCounters::default();
        let _serial = crate::live::signals::test_lock();
        let report = crate::live::run(&mut src, &ring, settings, &counters, |_| Ok(())).unwrap();
        assert_eq!(report.captured, 8);
        assert_eq!(report.strobe, Some((8, 0)));
        let log = log.lock().unwrap();
        // The initial low, then a rise and a fall per frame.
        assert_eq!(log.len(), 1 + 2 * 8, "{log:?}");
        assert!(!log[0].1);
        for k in 0..8 {
            let ((rise, up), (fall, down)) = (log[1 + 2 * k], log[2 + 2 * k]);
            assert!(up && !down, "frame {k}");
            let width = fall - rise;
            // The first cycle's exposures are not known yet: a whole interval, capped at 50%
            // of 100 ms; then 1 ms + 2 ms and 1 ms + 8 ms in turn.
            let want = match k {
                0 | 1 => Duration::from_millis(50),
                _ if k % 2 == 0 => Duration::from_millis(3),
                _ => Duration::from_millis(9),
            };
            // Software timing on a shared machine, seen through the test pin's own clock: the
            // strobe times the pulse from its clock reading just before the rise, the pin
            // stamps the rise a little later, so the logged width can be short by that gap
            // (75 us seen in CI): 1 ms of slack below. Late wake-ups make it longer, never into
            // the next frame's request. (The exact width and the cap are checked on a fake
            // clock in the platform's Strobe tests.)
            assert!(
                width + Duration::from_millis(1) >= want
                    && width < want + Duration::from_millis(45),
                "frame {k}: {width:?}, want {want:?}"
            );
        }
    }
}
