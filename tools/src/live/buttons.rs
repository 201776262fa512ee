//! The buttons of `mesopic run`: GPIO input lines (`--button-record`, `--button-reset`,
//! `--button-mode` on `--gpio-chip`), debounced, polled once per processed frame by
//! [`Controls::step`] before the frame goes through the pipeline:
//!
//! - record: starts a new numbered MCAP clip ([`ClipSwitch::start_next`]), or finishes the one
//!   being written (every frame processed between the two presses is in it);
//! - reset: the viewer back to the run's start state (`--start`), the tone mapper's temporal
//!   state and the exposure window forgotten ([`Engine::reset_adaptation`]);
//! - mode: the model's rendering switches between photopic (cones only) and the run's `--mode`
//!   (full unless `--mode` says otherwise; with `--mode photopic`, full).
//!
//! [`Controls`] is generic over the platform's [`EdgeInput`]: the Linux lines of
//! `backends::gpio_cdev` (cargo feature `gpio`) and the tests' `FakeInput` plug in the same way.
//! A poll reads only the edges already queued (no waiting) and allocates nothing; a press
//! allocates its message line (and a clip's start or a mode's rebuild allocate, once per
//! press). A line that fails (the chip unplugged) turns the buttons off with a warning; the run
//! goes on.

use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use mesopic_pipeline::render::Mode;
use mesopic_platform::gpio::{
    ButtonEvent, ButtonMode, ButtonPanel, ButtonRole, EdgeInput, Error as _, DEFAULT_DEBOUNCE,
};

use super::clips::ClipSwitch;
use super::config::{Kind, Resolver};
use crate::error::CmdError;
use crate::setup::Engine;

/// The GPIO chip option, shared by `run` and `record`.
#[derive(Debug, Clone, Default, Args)]
pub struct ChipArgs {
    /// The GPIO character device holding the --strobe line (and run's --button-* lines);
    /// needs a binary built with the cargo feature `gpio`. [default: /dev/gpiochip0]
    #[arg(long, value_name = "/dev/gpiochipN")]
    pub gpio_chip: Option<String>,
}

/// The button options of `mesopic run`.
#[derive(Debug, Clone, Default, Args)]
pub struct ButtonArgs {
    /// GPIO line (offset on --gpio-chip) of a record button: a press starts a new numbered
    /// clip in --record-dir, the next press finishes it (with --record, recording is on from
    /// the first frame and the first press finishes that clip). Needs the `gpio` feature.
    #[arg(long, value_name = "LINE", allow_hyphen_values = true)]
    pub button_record: Option<String>,
    /// GPIO line of a reset button: a press puts the viewer back to the --start state
    /// (adaptation and tone-mapping history forgotten). Needs the `gpio` feature.
    #[arg(long, value_name = "LINE", allow_hyphen_values = true)]
    pub button_reset: Option<String>,
    /// GPIO line of a mode button: a press switches the rendering between photopic (cones
    /// only) and --mode (full; with --mode photopic, full). Needs the `gpio` feature.
    #[arg(long, value_name = "LINE", allow_hyphen_values = true)]
    pub button_mode: Option<String>,
    /// The buttons drive their lines high when pressed (default: pressed = low, a button to
    /// ground with a pull-up).
    #[arg(long)]
    pub button_active_high: bool,
    /// A button's new level counts once it has held this long (contacts bounce for 1-10 ms).
    /// [default: 20]
    #[arg(long, value_name = "MS", allow_hyphen_values = true)]
    pub debounce_ms: Option<String>,
    /// Where the record button's clips go, numbered: DIR/clip-001.mcap, clip-002.mcap, ...
    /// (never over an existing file). [default: beside --record PATH and named after it
    /// (PATH-001.mcap, ...) if given, else ./mesopic-out/]
    #[arg(long, value_name = "DIR")]
    pub record_dir: Option<String>,
}

/// Config keys of [`ChipArgs`].
pub const CHIP_KEYS: &[(&str, Kind)] = &[("gpio_chip", Kind::Str)];

/// Config keys of [`ButtonArgs`].
pub const BUTTON_KEYS: &[(&str, Kind)] = &[
    ("button_record", Kind::Int),
    ("button_reset", Kind::Int),
    ("button_mode", Kind::Int),
    ("button_active_high", Kind::Bool),
    ("debounce_ms", Kind::Num),
    ("record_dir", Kind::Str),
];

/// The chip when `--gpio-chip` is not given: the first (and on most boards the header's).
pub const DEFAULT_CHIP: &str = "/dev/gpiochip0";

/// The record button's directory when neither `--record-dir` nor `--record` is given: the
/// run's default output directory.
pub const DEFAULT_RECORD_DIR: &str = "./mesopic-out/";

/// Longest debounce: a second of hold is no longer a button press anyone makes.
const MAX_DEBOUNCE_MS: f64 = 1000.0;

/// Largest line offset accepted: far above any chip's line count (the backend checks the
/// real one), small enough that a typo like a pin's physical number times 100 is caught.
const MAX_LINE: u32 = 4095;

/// The message for a GPIO option in a binary built without the backend.
pub fn not_built(flag: &str) -> CmdError {
    CmdError::Usage(format!(
        "{flag}: GPIO is not built in this binary (rebuild with the cargo feature `gpio`: \
         cargo build --release -p mesopic-tools --features gpio)"
    ))
}

/// Parses a line offset.
pub fn parse_line(flag: &str, text: &str) -> Result<u32, CmdError> {
    text.trim()
        .parse::<u32>()
        .ok()
        .filter(|&l| l <= MAX_LINE)
        .ok_or_else(|| {
            CmdError::Usage(format!(
                "{flag} {text:?}: expected a GPIO line offset from 0 to {MAX_LINE} (`gpioinfo` \
                 lists a chip's lines)"
            ))
        })
}

/// The buttons asked for by the flags and the config.
#[derive(Debug, Clone, PartialEq)]
pub struct ButtonConfig {
    pub chip: PathBuf,
    /// (role, line offset) of each button given.
    pub lines: Vec<(ButtonRole, u32)>,
    /// Pressed = low.
    pub active_low: bool,
    pub debounce: Duration,
    /// `--record-dir`, if given.
    pub record_dir: Option<PathBuf>,
}

impl ButtonConfig {
    /// Resolves the button options (flags over the config); `None` if no button is given. In a
    /// binary without the `gpio` feature a button is a usage error naming the feature.
    pub fn resolve(
        chip: &ChipArgs,
        a: &ButtonArgs,
        r: &Resolver,
    ) -> Result<Option<ButtonConfig>, CmdError> {
        let mut lines = Vec::new();
        for (flag, key, value, role) in [
            (
                "--button-record",
                "button_record",
                &a.button_record,
                ButtonRole::Record,
            ),
            (
                "--button-reset",
                "button_reset",
                &a.button_reset,
                ButtonRole::ResetAdaptation,
            ),
            (
                "--button-mode",
                "button_mode",
                &a.button_mode,
                ButtonRole::Mode,
            ),
        ] {
            if let Some(s) = r.get(value.as_deref(), key, None) {
                if !cfg!(feature = "gpio") {
                    return Err(s
                        .parse(|_| -> Result<(), CmdError> { Err(not_built(flag)) })
                        .unwrap_err());
                }
                let line = s.parse(|t| parse_line(flag, t))?;
                if let Some((other, _)) = lines.iter().find(|(_, l)| *l == line) {
                    return Err(CmdError::Usage(format!(
                        "{flag} {line}: line {line} is already the {} button's",
                        role_name(*other)
                    )));
                }
                lines.push((role, line));
            }
        }
        if lines.is_empty() {
            return Ok(None);
        }
        let chip = PathBuf::from(
            r.value(chip.gpio_chip.as_deref(), "gpio_chip", DEFAULT_CHIP)
                .value,
        );
        let debounce_ms = r
            .value(a.debounce_ms.as_deref(), "debounce_ms", "")
            .parse(|t| {
                if t.is_empty() {
                    return Ok(DEFAULT_DEBOUNCE.as_secs_f64() * 1e3);
                }
                t.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && (0.0..=MAX_DEBOUNCE_MS).contains(v))
                    .ok_or_else(|| {
                        CmdError::Usage(format!(
                            "--debounce-ms {t:?}: expected 0 to {MAX_DEBOUNCE_MS} ms"
                        ))
                    })
            })?;
        Ok(Some(ButtonConfig {
            chip,
            lines,
            active_low: !r.switch(a.button_active_high, "button_active_high"),
            debounce: Duration::from_secs_f64(debounce_ms * 1e-3),
            record_dir: r
                .get(a.record_dir.as_deref(), "record_dir", None)
                .map(|s| PathBuf::from(s.value)),
        }))
    }

    /// Whether a record button is given.
    pub fn has_record(&self) -> bool {
        self.lines.iter().any(|(r, _)| *r == ButtonRole::Record)
    }
}

/// A button role's name in messages.
pub fn role_name(role: ButtonRole) -> &'static str {
    match role {
        ButtonRole::Record => "record",
        ButtonRole::ResetAdaptation => "reset",
        ButtonRole::Mode => "mode",
    }
}

/// An input line of a binary built without the `gpio` feature: none can exist (the options
/// are refused by [`ButtonConfig::resolve`]), so `Controls<Line>` is never built there.
#[cfg(not(feature = "gpio"))]
#[derive(Debug)]
pub enum NoLine {}

#[cfg(not(feature = "gpio"))]
impl mesopic_platform::gpio::ErrorType for NoLine {
    type Error = mesopic_platform::SourceError;
}

#[cfg(not(feature = "gpio"))]
impl EdgeInput for NoLine {
    fn wait_edge(
        &mut self,
        _: Duration,
    ) -> Result<Option<mesopic_platform::gpio::Edge>, Self::Error> {
        match *self {}
    }
    fn level(&mut self) -> Result<bool, Self::Error> {
        match *self {}
    }
    fn now_ns(&self) -> u64 {
        match *self {}
    }
}

/// The input line of this build.
#[cfg(feature = "gpio")]
pub type Line = mesopic_platform::backends::gpio_cdev::CdevInput;
/// The input line of this build.
#[cfg(not(feature = "gpio"))]
pub type Line = NoLine;

/// Opens the lines of `cfg` on its chip (the `gpio` backend). A chip or line that does not
/// exist or is held by another program is a usage error (exit 2) naming it.
pub fn open(cfg: &ButtonConfig, mode: Mode, recording: bool) -> Result<Controls<Line>, CmdError> {
    #[cfg(feature = "gpio")]
    {
        use mesopic_platform::backends::gpio_cdev::CdevInput;
        let mut lines = Vec::with_capacity(cfg.lines.len());
        for &(role, offset) in &cfg.lines {
            let line = CdevInput::open(&cfg.chip, offset).map_err(|e| {
                let m = format!("--button-{} {offset}: {e}", role_name(role));
                match e.kind() {
                    mesopic_platform::ErrorKind::DeviceLost => CmdError::Runtime(m),
                    _ => CmdError::Usage(m),
                }
            })?;
            lines.push((role, line));
        }
        Controls::new(lines, cfg.active_low, cfg.debounce, mode, recording)
    }
    #[cfg(not(feature = "gpio"))]
    {
        let _ = (mode, recording);
        Err(not_built(&format!(
            "--button-{}",
            cfg.lines.first().map_or("record", |(r, _)| role_name(*r))
        )))
    }
}

/// Presses acted on, per role (for the summary and the tests).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Presses {
    pub record: u64,
    pub reset: u64,
    pub mode: u64,
}

/// The buttons and what their presses do to the engine and the recording.
pub struct Controls<I> {
    panel: ButtonPanel<I>,
    /// The rendering the mode button's "full" stands for (the run's `--mode`, or full).
    other_mode: Mode,
    presses: Presses,
    /// Set when a line failed: the buttons are off.
    lost: bool,
}

impl<I: EdgeInput> Controls<I> {
    /// Buttons on `lines` (one per role), pressed = low if `active_low`, debounced over
    /// `debounce`; the engine renders `mode` now, and a clip is being recorded if `recording`.
    // Without the `gpio` feature only the tests build buttons (on fake lines).
    #[cfg_attr(not(feature = "gpio"), allow(dead_code))]
    pub fn new(
        lines: impl IntoIterator<Item = (ButtonRole, I)>,
        active_low: bool,
        debounce: Duration,
        mode: Mode,
        recording: bool,
    ) -> Result<Controls<I>, CmdError> {
        let (start, other_mode) = match mode {
            Mode::Photopic => (ButtonMode::Photopic, Mode::Full),
            m => (ButtonMode::Full, m),
        };
        let mut panel = ButtonPanel::new(recording, start);
        for (role, line) in lines {
            panel
                .add(line, role, active_low, debounce)
                .map_err(|e| CmdError::Usage(format!("--button-{}: {e}", role_name(role))))?;
        }
        Ok(Controls {
            panel,
            other_mode,
            presses: Presses::default(),
            lost: false,
        })
    }

    /// The presses acted on so far.
    pub fn presses(&self) -> Presses {
        self.presses
    }

    /// The control step of one frame, before the frame is processed: reads the edges queued
    /// on the lines and acts on each debounced press. A recording that cannot start or finish
    /// is reported (and kept as the run's recording error) without stopping the run; an
    /// engine that cannot be rebuilt for a mode is an error.
    pub fn step(&mut self, engine: &mut Engine, clips: &mut ClipSwitch) -> Result<(), CmdError> {
        if self.lost {
            return Ok(());
        }
        let mut failed = None;
        let other = self.other_mode;
        let presses = &mut self.presses;
        let polled = self.panel.poll(|e| {
            if failed.is_none() {
                if let Err(x) = act(e, other, engine, clips, presses) {
                    failed = Some(x);
                }
            }
        });
        if let Err(e) = polled {
            eprintln!(
                "mesopic: buttons: {e} ({}); the buttons are off for the rest of the run",
                e.kind().name()
            );
            self.lost = true;
        }
        failed.map_or(Ok(()), Err)
    }
}

/// Acts on one press.
fn act(
    e: ButtonEvent,
    other: Mode,
    engine: &mut Engine,
    clips: &mut ClipSwitch,
    presses: &mut Presses,
) -> Result<(), CmdError> {
    match e {
        // The clip's own state decides (not the panel's toggle): a clip that failed to start
        // or stopped on a write error is off, and the next press starts one.
        ButtonEvent::Record(_) => {
            presses.record += 1;
            if clips.is_recording() {
                match clips.stop() {
                    Ok(Some((p, n))) => {
                        eprintln!("mesopic: recording finished: {} ({n} frames)", p.display())
                    }
                    Ok(None) => {}
                    Err(e) => {
                        eprintln!("mesopic: recording could not be finished: {e}");
                        clips.fail(e);
                    }
                }
            } else {
                match clips.start_next() {
                    Ok(p) => eprintln!("mesopic: recording started: {}", p.display()),
                    Err(e) => {
                        eprintln!("mesopic: recording not started: {e}");
                        clips.fail(e);
                    }
                }
            }
        }
        ButtonEvent::ResetAdaptation => {
            presses.reset += 1;
            engine.reset_adaptation()?;
            eprintln!("mesopic: viewer reset to the start state");
        }
        ButtonEvent::Mode(m) => {
            presses.mode += 1;
            let mode = match m {
                ButtonMode::Photopic => Mode::Photopic,
                ButtonMode::Full => other,
            };
            engine.set_mode(mode)?;
            eprintln!("mesopic: rendering {}", mode.name());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    //! The buttons on fake lines ([`FakeInput`] on a [`FakeClock`]) driving the real loop:
    //! the capture thread and ring of [`crate::live::run`] over the virtual camera, and per
    //! frame the calls `mesopic run` makes ([`Controls::step`], [`Engine::process`],
    //! [`ClipSwitch::write`]). The clock reads frame k's time, k x 100 ms, at frame k's poll.

    use super::*;
    use crate::live::clips::ClipSpec;
    use crate::live::ring::FrameRing;
    use crate::live::{CaptureSettings, LiveCounters, LiveSource, Pacing};
    use crate::setup::{self, EngineSpec, FrameOrigin};
    use mesopic_pipeline::model::adaptation::Thresholds;
    use mesopic_pipeline::pipeline::{FrameReport, StartState};
    use mesopic_platform::gpio::fake::{FakeClock, FakeInput};
    use mesopic_platform::gpio::Edge;
    use mesopic_platform::recording::ClipReader;
    use mesopic_platform::virtual_camera::scenario::Scenario;
    use mesopic_platform::virtual_camera::{ExposureMode, VirtualCamera, VirtualCameraConfig};
    use mesopic_platform::{BracketSchedule, FrameInfo, RawFrameBuf};
    use std::cell::RefCell;
    use std::collections::VecDeque;
    use std::path::Path;
    use std::rc::Rc;

    const MS: u64 = 1_000_000;
    /// The frame interval of the tests' clock: 10 fps, as the virtual camera's default.
    const FRAME_NS: u64 = 100 * MS;
    /// The debounce of the tests: the default, 20 ms.
    const HOLD: Duration = DEFAULT_DEBOUNCE;

    fn camera() -> LiveSource {
        // Moonlight: rods and cones both matter, so the full and the photopic renderings
        // differ. One fixed exposure (the oracle's longest for this scene), so every frame
        // is one whole merge and the comparisons below are exact.
        let config = VirtualCameraConfig {
            exposure: ExposureMode::Fixed(BracketSchedule::single(0.08, 16.0).unwrap()),
            width: 64,
            height: 48,
            fps: 10.0,
            time_scale: 60.0,
            seed: 3,
            ..VirtualCameraConfig::new(Scenario::Moonlight)
        };
        Box::new(VirtualCamera::new(config).unwrap())
    }

    fn engine(mode: Mode, start: StartState) -> Engine {
        let format = camera().format();
        let spec = EngineSpec {
            calibration: setup::load_calibration(None, FrameOrigin::SimulatedSensor).unwrap(),
            mode,
            start,
            time_scale: 1.0,
            side_by_side: false,
            threads: 1,
            mesopic_compression: mesopic_pipeline::render::MesopicCompression::Off,
        };
        Engine::new(spec, format).unwrap()
    }

    fn clip_spec() -> ClipSpec {
        ClipSpec {
            format: camera().format(),
            processed: None,
            telemetry: true,
            metadata: Default::default(),
        }
    }

    fn dir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("mesopic-buttons-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Pushes `(level, t_ms)` edges.
    fn edges(q: &Rc<RefCell<VecDeque<Edge>>>, list: &[(bool, f64)]) {
        for &(level, t) in list {
            q.borrow_mut().push_back(Edge {
                level,
                timestamp_ns: (t * MS as f64) as u64,
            });
        }
    }

    /// What the loop saw at one frame.
    struct Seen {
        info: FrameInfo,
        buf: RawFrameBuf,
        report: FrameReport,
        rgb: Vec<u8>,
        recording: Option<std::path::PathBuf>,
    }

    /// Runs `frames` frames of the camera through the live loop with the buttons; returns
    /// what each frame saw (the test's own record: allocating here is the test's, not the
    /// loop's).
    fn run(
        frames: u64,
        clock: &FakeClock,
        controls: &mut Controls<FakeInput>,
        engine: &mut Engine,
        clips: &mut ClipSwitch,
    ) -> Vec<Seen> {
        let mut src = camera();
        let ring = FrameRing::new(src.format(), 2, Pacing::Fast.overflow());
        let settings = CaptureSettings {
            frames,
            pacing: Pacing::Fast,
            auto: None,
            strobe: None,
        };
        let counters = LiveCounters::default();
        let _serial = crate::live::signals::test_lock();
        let mut seen = Vec::new();
        let mut k = 0u64;
        crate::live::run(&mut src, &ring, settings, &counters, |slot| {
            clock.set(k * FRAME_NS);
            controls.step(engine, clips)?;
            let report = engine.process(&slot.buf, &slot.info)?;
            if clips.is_recording() {
                let t = setup::telemetry(&slot.info, &report, ring.dropped(), &[]);
                clips.write(&slot.buf, &slot.info, engine.output(), &t);
            }
            seen.push(Seen {
                info: slot.info,
                buf: slot.buf.clone(),
                report,
                rgb: engine.output().to_vec(),
                recording: clips.recording().map(|(p, _)| p.to_path_buf()),
            });
            k += 1;
            Ok(())
        })
        .unwrap();
        assert_eq!(seen.len() as u64, frames);
        seen
    }

    /// One frame through a fresh engine.
    fn fresh(mode: Mode, start: StartState, s: &Seen) -> Vec<u8> {
        let mut e = engine(mode, start);
        e.process(&s.buf, &s.info).unwrap();
        e.output().to_vec()
    }

    /// Reads every raw frame of a clip: (sequence, samples) each, and checks the clip ended
    /// cleanly.
    fn frames_of(path: &Path) -> Vec<(u64, Vec<u16>)> {
        let mut r = ClipReader::open(path).unwrap();
        let mut buf = RawFrameBuf::new(r.format());
        let mut out = Vec::new();
        while let Some(info) = r.next_raw(&mut buf).unwrap() {
            out.push((info.meta.sequence, buf.data().to_vec()));
        }
        let rep = r.report();
        assert!(rep.truncated.is_none(), "{path:?} was not finished cleanly");
        assert_eq!(rep.frames, out.len() as u64);
        out
    }

    #[test]
    fn button_options_resolve_or_explain() {
        use crate::live::config::ConfigFile;
        let chip = ChipArgs::default();
        let none = ButtonArgs::default();
        let r = Resolver::default();
        assert_eq!(ButtonConfig::resolve(&chip, &none, &r).unwrap(), None);
        let a = ButtonArgs {
            button_record: Some("17".into()),
            button_mode: Some("22".into()),
            debounce_ms: Some("35".into()),
            ..ButtonArgs::default()
        };
        let got = ButtonConfig::resolve(&chip, &a, &r);
        if cfg!(feature = "gpio") {
            let c = got.unwrap().unwrap();
            assert_eq!(c.chip, PathBuf::from(DEFAULT_CHIP));
            assert_eq!(c.lines, [(ButtonRole::Record, 17), (ButtonRole::Mode, 22)]);
            assert_eq!(c.debounce, Duration::from_millis(35));
            assert!(c.active_low && c.has_record());
            let dup = ButtonArgs {
                button_reset: Some("17".into()),
                ..a.clone()
            };
            let e = ButtonConfig::resolve(&chip, &dup, &r).unwrap_err();
            assert_eq!(
                e.to_string(),
                "--button-reset 17: line 17 is already the record button's"
            );
            for bad in ["-1", "x", "5000"] {
                let b = ButtonArgs {
                    button_mode: Some(bad.into()),
                    ..ButtonArgs::default()
                };
                let e = ButtonConfig::resolve(&chip, &b, &r).unwrap_err();
                assert_eq!(e.exit_code(), 2, "{bad}");
            }
            // From the config file, flags winning.
            let keys: Vec<(&str, Kind)> = BUTTON_KEYS.iter().chain(CHIP_KEYS).copied().collect();
            let cf = ConfigFile::parse(
                "button_reset = 4\ngpio_chip = \"/dev/gpiochip1\"\nbutton_active_high = true\n",
                "run.toml",
                &keys,
            )
            .unwrap();
            let c = ButtonConfig::resolve(&chip, &none, &Resolver::new(Some(cf)))
                .unwrap()
                .unwrap();
            assert_eq!(c.chip, PathBuf::from("/dev/gpiochip1"));
            assert_eq!(c.lines, [(ButtonRole::ResetAdaptation, 4)]);
            assert!(!c.active_low);
        } else {
            // Without the backend: a usage error (exit 2) naming the flag and the feature.
            let e = got.unwrap_err();
            assert_eq!(e.exit_code(), 2);
            let m = e.to_string();
            assert!(
                m.starts_with("--button-record") && m.contains("`gpio`"),
                "{m}"
            );
        }
    }

    #[test]
    fn record_presses_start_and_finish_numbered_clips() {
        let clock = FakeClock::default();
        let line = FakeInput::new(&clock, true);
        let q = line.queue();
        let mut controls =
            Controls::new([(ButtonRole::Record, line)], true, HOLD, Mode::Full, false).unwrap();
        let d = dir("record");
        let mut clips = ClipSwitch::new(clip_spec(), &d, "clip", None);
        clips.create_dir().unwrap();
        // A file already named like the first clip: left alone, numbering goes past it.
        std::fs::write(d.join("clip-001.mcap"), b"not ours").unwrap();
        // Three bouncing presses: committed at the polls of frames 3 (300 ms), 16 and 23.
        edges(
            &q,
            &[
                (false, 205.0),
                (true, 205.3),
                (false, 205.6),
                (true, 400.0),
                (false, 400.4),
                (true, 400.8),
                (false, 1505.0),
                (true, 1505.5),
                (false, 1506.0),
                (true, 1700.0),
                (false, 2205.0),
                (true, 2400.0),
            ],
        );
        let mut e = engine(Mode::Full, StartState::AdaptedToGoal);
        let seen = run(30, &clock, &mut controls, &mut e, &mut clips);
        // The end of the run finishes the clip being recorded, as `mesopic run` does.
        let last = clips.stop().unwrap().unwrap();
        assert_eq!(controls.presses().record, 3);
        let (a, b) = (d.join("clip-002.mcap"), d.join("clip-003.mcap"));
        assert_eq!(std::fs::read(d.join("clip-001.mcap")).unwrap(), b"not ours");
        assert_eq!(last, (b.clone(), 7));
        // Frames 3..=15 went to the first clip, 23..=29 to the second (worked by hand from
        // the press times above), and the loop's own view agrees.
        let in_clip = |p: &Path| -> Vec<u64> {
            seen.iter()
                .filter(|s| s.recording.as_deref() == Some(p))
                .map(|s| s.info.meta.sequence)
                .collect()
        };
        assert_eq!(in_clip(&a), (3..=15).collect::<Vec<_>>());
        assert_eq!(in_clip(&b), (23..=29).collect::<Vec<_>>());
        // Each clip holds exactly those frames, sample for sample.
        for (p, range) in [(&a, 3..=15), (&b, 23..=29)] {
            let got = frames_of(p);
            let want: Vec<(u64, Vec<u16>)> = range
                .map(|k| (k, seen[k as usize].buf.data().to_vec()))
                .collect();
            assert_eq!(got.len(), want.len(), "{p:?}");
            assert!(got == want, "{p:?}: other frames than the loop processed");
        }
        assert_eq!(clips.finished(), [(a, 13), (b, 7)]);
        assert!(clips.failure().is_none());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn with_record_the_first_press_finishes_that_clip_and_the_next_starts_a_numbered_one() {
        let clock = FakeClock::default();
        let line = FakeInput::new(&clock, true);
        let q = line.queue();
        // `--record night.mcap --button-record LINE`: on from the first frame.
        let mut controls =
            Controls::new([(ButtonRole::Record, line)], true, HOLD, Mode::Full, true).unwrap();
        let d = dir("record-path");
        std::fs::create_dir_all(&d).unwrap();
        let night = d.join("night.mcap");
        let mut clips = ClipSwitch::beside(clip_spec(), &night, None);
        clips.start_at(&night).unwrap();
        // Presses committed at frames 5 and 8.
        edges(
            &q,
            &[(false, 405.0), (true, 600.0), (false, 705.0), (true, 900.0)],
        );
        let mut e = engine(Mode::Full, StartState::AdaptedToGoal);
        let seen = run(12, &clock, &mut controls, &mut e, &mut clips);
        clips.stop().unwrap();
        let next = d.join("night-001.mcap");
        assert_eq!(clips.finished(), [(night.clone(), 5), (next.clone(), 4)]);
        let seqs = |p: &Path| frames_of(p).into_iter().map(|f| f.0).collect::<Vec<_>>();
        assert_eq!(seqs(&night), [0, 1, 2, 3, 4]);
        assert_eq!(seqs(&next), [8, 9, 10, 11]);
        assert!(seen[6].recording.is_none());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn an_idle_poll_allocates_nothing() {
        let clock = FakeClock::default();
        let lines = [
            ButtonRole::Record,
            ButtonRole::ResetAdaptation,
            ButtonRole::Mode,
        ]
        .map(|r| (r, FakeInput::new(&clock, true)));
        let reset_q = lines[1].1.queue();
        let mut controls = Controls::new(lines, true, HOLD, Mode::Full, false).unwrap();
        let mut e = engine(Mode::Full, StartState::AdaptedToGoal);
        let mut clips = ClipSwitch::new(clip_spec(), &dir("idle"), "clip", None);
        // A press still bouncing (not yet committed) is read too.
        edges(&reset_q, &[(false, 500.0), (true, 500.5), (false, 501.0)]);
        // The counting allocator of `main.rs` counts this test binary's allocations too.
        let probe = mesopic_pipeline::alloc_count::thread_allocations();
        drop(std::hint::black_box(Box::new(1u64)));
        let before = mesopic_pipeline::alloc_count::thread_allocations();
        assert!(before > probe, "the allocation counter is not installed");
        for k in 0..100 {
            // 100 polls, 0.1 ms apart: the press at 501 ms is still within its debounce.
            clock.set(495 * MS + k * MS / 10);
            controls.step(&mut e, &mut clips).unwrap();
        }
        let allocations = mesopic_pipeline::alloc_count::thread_allocations() - before;
        assert_eq!(allocations, 0);
        assert_eq!(controls.presses(), Presses::default());
    }

    #[test]
    fn a_bounce_burst_is_one_press_and_a_glitch_none() {
        let clock = FakeClock::default();
        let line = FakeInput::new(&clock, true);
        let q = line.queue();
        let mut controls =
            Controls::new([(ButtonRole::Mode, line)], true, HOLD, Mode::Full, false).unwrap();
        // A press whose contact bounces for 3 ms (four falling edges: counted each, the mode
        // would toggle back to full), a release with bounces, then a 5 ms glitch (shorter
        // than the 20 ms debounce) that is no press.
        edges(
            &q,
            &[
                (false, 100.0),
                (true, 100.6),
                (false, 101.1),
                (true, 101.9),
                (false, 102.4),
                (true, 102.7),
                (false, 103.0),
                (true, 500.0),
                (false, 500.5),
                (true, 501.0),
                (false, 1000.0),
                (true, 1005.0),
            ],
        );
        let mut e = engine(Mode::Full, StartState::AdaptedToGoal);
        let mut clips = ClipSwitch::new(clip_spec(), &dir("bounce"), "clip", None);
        run(15, &clock, &mut controls, &mut e, &mut clips);
        assert_eq!(
            controls.presses(),
            Presses {
                mode: 1,
                ..Presses::default()
            }
        );
        assert_eq!(e.mode(), Mode::Photopic);
    }

    #[test]
    fn reset_puts_the_next_frame_back_to_the_start_state() {
        let clock = FakeClock::default();
        let line = FakeInput::new(&clock, true);
        let q = line.queue();
        let mut controls = Controls::new(
            [(ButtonRole::ResetAdaptation, line)],
            true,
            HOLD,
            Mode::Full,
            false,
        )
        .unwrap();
        // A viewer far brighter-adapted than the moonlit scene: the thresholds fall frame by
        // frame. Reset pressed at 905 ms: frame 10 is the first after it.
        let s0 = StartState::Explicit(Thresholds {
            cones: 5.0,
            rods: 2.0,
        });
        edges(&q, &[(false, 905.0), (true, 1200.0)]);
        let mut e = engine(Mode::Full, s0);
        let mut clips = ClipSwitch::new(clip_spec(), &dir("reset"), "clip", None);
        let seen = run(14, &clock, &mut controls, &mut e, &mut clips);
        assert_eq!(controls.presses().reset, 1);
        // The start state as the model holds it (thresholds are clamped to its range).
        let start = seen[0].report.state;
        assert_eq!(start.cones, 5.0);
        assert!(
            seen[9].report.state.cones < 0.5 * start.cones,
            "the viewer adapted before the reset: {:?}",
            seen[9].report.state
        );
        assert_eq!(seen[10].report.state, start, "the frame after the reset");
        // The whole frame is a fresh start's: adaptation and tone mapper history forgotten.
        assert!(
            seen[10].rgb == fresh(Mode::Full, s0, &seen[10]),
            "not a fresh start"
        );
        assert!(
            seen[9].rgb != fresh(Mode::Full, s0, &seen[9]),
            "no history to forget"
        );
        assert!(seen[11].report.state.cones < start.cones, "adapting again");
    }

    #[test]
    fn mode_switches_to_the_photopic_rendering_and_back() {
        let clock = FakeClock::default();
        let line = FakeInput::new(&clock, true);
        let q = line.queue();
        let mut controls =
            Controls::new([(ButtonRole::Mode, line)], true, HOLD, Mode::Full, false).unwrap();
        // Presses committed at frames 6 and 11.
        edges(
            &q,
            &[
                (false, 505.0),
                (true, 700.0),
                (false, 1005.0),
                (true, 1200.0),
            ],
        );
        let start = StartState::Explicit(Thresholds {
            cones: 0.01,
            rods: 0.004,
        });
        let mut e = engine(Mode::Full, start);
        let mut clips = ClipSwitch::new(clip_spec(), &dir("mode"), "clip", None);
        let seen = run(14, &clock, &mut controls, &mut e, &mut clips);
        assert_eq!(controls.presses().mode, 2);
        assert_eq!(e.mode(), Mode::Full);
        // Frame 6: a photopic pipeline at the viewer's state of frame 5, on the same frame.
        let at = |k: usize| StartState::Explicit(seen[k - 1].report.state);
        let photopic = fresh(Mode::Photopic, at(6), &seen[6]);
        let full = fresh(Mode::Full, at(6), &seen[6]);
        assert!(
            photopic != full,
            "the scene renders differently without rods"
        );
        assert!(
            seen[6].rgb == photopic,
            "frame 6 is not the photopic rendering"
        );
        // The viewer's adaptation goes on after the switch (the rebuilt pipeline carries the
        // thresholds over and steps again from its second frame).
        assert_ne!(seen[8].report.state, seen[6].report.state);
        // Frame 11: back to the full model.
        assert!(
            seen[11].rgb == fresh(Mode::Full, at(11), &seen[11]),
            "frame 11 not full"
        );
        assert!(seen[11].rgb != fresh(Mode::Photopic, at(11), &seen[11]));
    }
}
