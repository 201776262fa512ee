//! GPIO lines at the camera: small traits in the embedded-hal style (each implementation has its
//! own error type answering [`Error::kind`]), the logic built on them, and a fake for tests.
//!
//! - [`OutputPin`]: one output line. [`Strobe`] pulses it once per exposure: an IR illuminator
//!   lit for the exposure (plus a lead time, capped at a duty cycle the LEDs can take), or a sync
//!   output of fixed width at each frame start.
//! - [`EdgeInput`]: one input line with kernel edge events. [`Debouncer`] turns a bouncing
//!   contact into clean level changes; [`ButtonPanel`] maps buttons to [`ButtonEvent`]s: record
//!   on/off, reset adaptation, mode photopic/full.
//! - [`fake`]: [`fake::FakeOutput`], [`fake::FakeInput`] on a shared [`fake::FakeClock`], for the
//!   tests here and for the run loop's.
//!
//! The Linux backend (`/dev/gpiochipN` through `gpio-cdev`) is
//! `backends::gpio_cdev`, behind the `gpio` feature.
//!
//! Times are nanoseconds on the clock of the input's edge timestamps ([`EdgeInput::now_ns`]).
//! Nothing here allocates after construction.

pub use crate::source::{Error, ErrorKind, SourceError};
use std::time::Duration;

/// The error type of a GPIO line (embedded-hal's `ErrorType` pattern).
pub trait ErrorType {
    /// The line's error; generic code reads its [`Error::kind`].
    type Error: Error;
}

/// One output line.
pub trait OutputPin: ErrorType {
    /// Drives the line high (`true`) or low, as the line is wired (active-low lines are
    /// inverted by the backend's configuration, not here).
    fn set_level(&mut self, high: bool) -> Result<(), Self::Error>;
}

/// A level change on an input line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Edge {
    /// The level after the edge (`true` = high).
    pub level: bool,
    /// When it happened, ns on [`EdgeInput::now_ns`]'s clock.
    pub timestamp_ns: u64,
}

/// One input line with edge events.
pub trait EdgeInput: ErrorType {
    /// The next edge, waiting up to `timeout` (zero: only one already queued); `Ok(None)` if
    /// none came.
    fn wait_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, Self::Error>;
    /// The line's level now.
    fn level(&mut self) -> Result<bool, Self::Error>;
    /// Now, on the clock of the edge timestamps.
    fn now_ns(&self) -> u64;
}

/// Turns the edges of a bouncing contact into clean level changes: a new level counts once it
/// has held for `hold`; a return to the old level before then cancels it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Debouncer {
    stable: bool,
    pending: Option<(bool, u64)>,
    hold_ns: u64,
}

/// A debounce time that suits push buttons: contacts bounce for 1-10 ms, a deliberate press
/// lasts 50 ms or more.
pub const DEFAULT_DEBOUNCE: Duration = Duration::from_millis(20);

impl Debouncer {
    /// A debouncer for a line now at `level`.
    pub fn new(level: bool, hold: Duration) -> Debouncer {
        Debouncer {
            stable: level,
            pending: None,
            hold_ns: hold.as_nanos().min(u64::MAX as u128) as u64,
        }
    }

    /// The debounced level.
    pub fn level(&self) -> bool {
        self.stable
    }

    /// Feeds an edge; returns the new debounced level if a pending one had held long enough
    /// before this edge.
    pub fn edge(&mut self, e: Edge) -> Option<bool> {
        let committed = self.poll(e.timestamp_ns);
        self.pending = if e.level == self.stable {
            None
        } else {
            // A later edge to the same pending level (a missed opposite edge) keeps the older
            // start: the level has been there at least since then.
            match self.pending {
                Some((l, t)) if l == e.level => Some((l, t)),
                _ => Some((e.level, e.timestamp_ns)),
            }
        };
        committed
    }

    /// Returns the new debounced level once a pending one has held for the hold time at
    /// `now_ns`.
    pub fn poll(&mut self, now_ns: u64) -> Option<bool> {
        match self.pending {
            Some((level, t)) if now_ns.saturating_sub(t) >= self.hold_ns => {
                self.stable = level;
                self.pending = None;
                Some(level)
            }
            _ => None,
        }
    }
}

/// What a button does when pressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ButtonRole {
    /// Starts or stops recording.
    Record,
    /// Resets the viewer's adaptation state.
    ResetAdaptation,
    /// Switches between the full mesopic rendering and the photopic one.
    Mode,
}

/// The rendering mode the mode button switches between.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ButtonMode {
    /// The full model.
    Full,
    /// Cones only.
    Photopic,
}

/// What the buttons asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ButtonEvent {
    /// Recording is now on (`true`) or off.
    Record(bool),
    /// Reset the adaptation state.
    ResetAdaptation,
    /// The rendering mode is now this.
    Mode(ButtonMode),
}

/// One button: its line, role, wiring and debouncer.
#[derive(Debug)]
struct Button<I> {
    line: I,
    role: ButtonRole,
    active_low: bool,
    debouncer: Debouncer,
}

/// Most buttons a panel holds: one per role.
pub const MAX_BUTTONS: usize = 3;

/// Buttons on input lines, debounced, turned into [`ButtonEvent`]s with the record and mode
/// state they toggle.
#[derive(Debug)]
pub struct ButtonPanel<I> {
    buttons: [Option<Button<I>>; MAX_BUTTONS],
    recording: bool,
    mode: ButtonMode,
}

impl<I: EdgeInput> ButtonPanel<I> {
    /// An empty panel; recording starts `recording`, the mode `mode`.
    pub fn new(recording: bool, mode: ButtonMode) -> ButtonPanel<I> {
        ButtonPanel {
            buttons: [None, None, None],
            recording,
            mode,
        }
    }

    /// Adds a button on `line` (pressed = low if `active_low`, the usual wiring with a pull-up),
    /// debounced over `hold`. One button per role.
    pub fn add(
        &mut self,
        mut line: I,
        role: ButtonRole,
        active_low: bool,
        hold: Duration,
    ) -> Result<(), SourceError> {
        if self.buttons.iter().flatten().any(|b| b.role == role) {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!("a second {role:?} button; one line per role"),
            ));
        }
        let level = line
            .level()
            .map_err(|e| SourceError::new(e.kind(), format!("reading the {role:?} button: {e}")))?;
        let slot = self
            .buttons
            .iter_mut()
            .find(|b| b.is_none())
            .expect("one slot per role, and roles are distinct");
        *slot = Some(Button {
            line,
            role,
            active_low,
            debouncer: Debouncer::new(level, hold),
        });
        Ok(())
    }

    /// Whether recording is on.
    pub fn recording(&self) -> bool {
        self.recording
    }

    /// The rendering mode.
    pub fn mode(&self) -> ButtonMode {
        self.mode
    }

    /// Reads the edges queued on every line (without waiting) and calls `on_event` for each
    /// debounced press. Call it once per frame.
    pub fn poll(&mut self, mut on_event: impl FnMut(ButtonEvent)) -> Result<(), I::Error> {
        for b in self.buttons.iter_mut().flatten() {
            while let Some(e) = b.line.wait_edge(Duration::ZERO)? {
                if let Some(l) = b.debouncer.edge(e) {
                    Self::press(b, l, &mut self.recording, &mut self.mode, &mut on_event);
                }
            }
            let now = b.line.now_ns();
            if let Some(l) = b.debouncer.poll(now) {
                Self::press(b, l, &mut self.recording, &mut self.mode, &mut on_event);
            }
        }
        Ok(())
    }

    fn press(
        b: &Button<I>,
        level: bool,
        recording: &mut bool,
        mode: &mut ButtonMode,
        on_event: &mut impl FnMut(ButtonEvent),
    ) {
        // A press is the change to the active level; the release does nothing.
        if level == b.active_low {
            return;
        }
        on_event(match b.role {
            ButtonRole::Record => {
                *recording = !*recording;
                ButtonEvent::Record(*recording)
            }
            ButtonRole::ResetAdaptation => ButtonEvent::ResetAdaptation,
            ButtonRole::Mode => {
                *mode = match *mode {
                    ButtonMode::Full => ButtonMode::Photopic,
                    ButtonMode::Photopic => ButtonMode::Full,
                };
                ButtonEvent::Mode(*mode)
            }
        });
    }
}

/// How a [`Strobe`] pulses its line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StrobeMode {
    /// An illuminator lit for each exposure: on `lead` before the exposure starts (LED drivers
    /// need time to reach full power), off when it ends, but never on for more than
    /// `max_duty` of the frame interval (the LEDs' thermal limit).
    Illuminator {
        /// Turn-on time before the exposure.
        lead: Duration,
        /// Largest fraction of the frame interval the line may be high, (0, 1].
        max_duty: f64,
    },
    /// A sync pulse of fixed width at each exposure start.
    Sync {
        /// Pulse width.
        width: Duration,
    },
}

impl StrobeMode {
    /// Checks the numbers.
    pub fn validate(&self) -> Result<(), SourceError> {
        match *self {
            StrobeMode::Illuminator { max_duty, .. } if !(max_duty > 0.0 && max_duty <= 1.0) => {
                Err(SourceError::new(
                    ErrorKind::Other,
                    format!("strobe duty cycle {max_duty}; expected more than 0, at most 1"),
                ))
            }
            StrobeMode::Sync { width } if width.is_zero() => Err(SourceError::new(
                ErrorKind::Other,
                "sync pulse of zero width; expected a positive width",
            )),
            _ => Ok(()),
        }
    }

    /// How long the line is high for an exposure of `exposure_s` in a frame interval of
    /// `interval_s`, ns.
    pub fn pulse_ns(&self, exposure_s: f64, interval_s: f64) -> u64 {
        let ns = |s: f64| (s.max(0.0) * 1e9).round() as u64;
        match *self {
            StrobeMode::Illuminator { lead, max_duty } => {
                let want = lead.as_nanos() as u64 + ns(exposure_s);
                want.min(ns(max_duty * interval_s))
            }
            StrobeMode::Sync { width } => width.as_nanos() as u64,
        }
    }
}

/// Pulses an output line once per exposure ([`StrobeMode`]). The capture loop calls
/// [`Strobe::begin`] when it starts (or triggers) an exposure and [`Strobe::poll`] often
/// enough to end the pulse (a backend with a hardware strobe output does both in hardware).
#[derive(Debug)]
pub struct Strobe<O> {
    pin: O,
    mode: StrobeMode,
    high_until: Option<u64>,
    pulses: u64,
}

impl<O: OutputPin> Strobe<O> {
    /// A strobe on `pin`, which is driven low now.
    pub fn new(mut pin: O, mode: StrobeMode) -> Result<Strobe<O>, SourceError> {
        mode.validate()?;
        pin.set_level(false)
            .map_err(|e| SourceError::new(e.kind(), format!("strobe line: {e}")))?;
        Ok(Strobe {
            pin,
            mode,
            high_until: None,
            pulses: 0,
        })
    }

    /// Raises the line for an exposure of `exposure_s` (frame interval `interval_s`) at
    /// `now_ns`; returns when it will fall. A pulse still high is extended to the new end.
    pub fn begin(
        &mut self,
        now_ns: u64,
        exposure_s: f64,
        interval_s: f64,
    ) -> Result<u64, O::Error> {
        let width = self.mode.pulse_ns(exposure_s, interval_s);
        if width == 0 {
            return Ok(now_ns);
        }
        self.pin.set_level(true)?;
        let until = now_ns + width;
        self.high_until = Some(until);
        self.pulses += 1;
        Ok(until)
    }

    /// Lowers the line if its pulse has ended at `now_ns`; returns whether it did.
    pub fn poll(&mut self, now_ns: u64) -> Result<bool, O::Error> {
        match self.high_until {
            Some(t) if now_ns >= t => {
                self.pin.set_level(false)?;
                self.high_until = None;
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    /// When the pulse now high ends, if one is.
    pub fn high_until(&self) -> Option<u64> {
        self.high_until
    }

    /// Pulses so far.
    pub fn pulses(&self) -> u64 {
        self.pulses
    }

    /// The line.
    pub fn pin(&self) -> &O {
        &self.pin
    }
}

/// Fake lines for tests: every level change and edge is on a shared, hand-driven clock.
pub mod fake {
    use super::*;
    use std::cell::{Cell, RefCell};
    use std::collections::VecDeque;
    use std::rc::Rc;

    /// A clock the test moves by hand, shared by the fake lines.
    #[derive(Debug, Clone, Default)]
    pub struct FakeClock(Rc<Cell<u64>>);

    impl FakeClock {
        /// Now, ns.
        pub fn now(&self) -> u64 {
            self.0.get()
        }
        /// Moves the clock to `t` ns.
        pub fn set(&self, t: u64) {
            self.0.set(t)
        }
    }

    /// An output line recording each level it is set to, with the time, and able to fail
    /// ("unplugged") on demand.
    #[derive(Debug)]
    pub struct FakeOutput {
        clock: FakeClock,
        log: Rc<RefCell<Vec<(u64, bool)>>>,
        lost: Rc<Cell<bool>>,
    }

    impl FakeOutput {
        /// A line on `clock`.
        pub fn new(clock: &FakeClock) -> FakeOutput {
            FakeOutput {
                clock: clock.clone(),
                log: Rc::default(),
                lost: Rc::default(),
            }
        }
        /// The levels set so far, with their times (shared: clone it before moving the line).
        pub fn log(&self) -> Rc<RefCell<Vec<(u64, bool)>>> {
            self.log.clone()
        }
        /// A switch that makes every later call fail with [`ErrorKind::DeviceLost`].
        pub fn lost_switch(&self) -> Rc<Cell<bool>> {
            self.lost.clone()
        }
    }

    impl ErrorType for FakeOutput {
        type Error = SourceError;
    }

    impl OutputPin for FakeOutput {
        fn set_level(&mut self, high: bool) -> Result<(), SourceError> {
            if self.lost.get() {
                return Err(SourceError::new(
                    ErrorKind::DeviceLost,
                    "fake line unplugged",
                ));
            }
            self.log.borrow_mut().push((self.clock.now(), high));
            Ok(())
        }
    }

    /// An input line fed with edges by the test.
    #[derive(Debug)]
    pub struct FakeInput {
        clock: FakeClock,
        level: bool,
        queue: Rc<RefCell<VecDeque<Edge>>>,
    }

    impl FakeInput {
        /// A line at `level` on `clock`.
        pub fn new(clock: &FakeClock, level: bool) -> FakeInput {
            FakeInput {
                clock: clock.clone(),
                level,
                queue: Rc::default(),
            }
        }
        /// The edge queue (shared: the test pushes edges into it after moving the line).
        pub fn queue(&self) -> Rc<RefCell<VecDeque<Edge>>> {
            self.queue.clone()
        }
    }

    impl ErrorType for FakeInput {
        type Error = SourceError;
    }

    impl EdgeInput for FakeInput {
        fn wait_edge(&mut self, timeout: Duration) -> Result<Option<Edge>, SourceError> {
            let deadline = self.clock.now() + timeout.as_nanos() as u64;
            let mut q = self.queue.borrow_mut();
            match q.front() {
                Some(e) if e.timestamp_ns <= deadline => {
                    let e = q.pop_front().expect("front exists");
                    self.level = e.level;
                    self.clock.set(self.clock.now().max(e.timestamp_ns));
                    Ok(Some(e))
                }
                _ => {
                    self.clock.set(deadline);
                    Ok(None)
                }
            }
        }
        fn level(&mut self) -> Result<bool, SourceError> {
            Ok(self.level)
        }
        fn now_ns(&self) -> u64 {
            self.clock.now()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fake::*;
    use super::*;

    const MS: u64 = 1_000_000;

    fn edge(level: bool, t_ms: f64) -> Edge {
        Edge {
            level,
            timestamp_ns: (t_ms * MS as f64) as u64,
        }
    }

    #[test]
    fn debouncer_ignores_bounces_and_glitches() {
        let mut d = Debouncer::new(true, Duration::from_millis(20));
        // A contact touched and bouncing for 3 ms that ends released (the last edge is high).
        for (i, t) in [0.0, 0.4, 0.9, 1.5, 2.2, 3.0].iter().enumerate() {
            assert_eq!(d.edge(edge(i % 2 == 1, *t)), None);
        }
        assert_eq!(d.poll(30 * MS), None, "the contact ended high: no press");
        assert!(d.level());
        // A real press: bounces then low from 101 ms on.
        for (l, t) in [(false, 100.0), (true, 100.5), (false, 101.0)] {
            assert_eq!(d.edge(edge(l, t)), None);
        }
        assert_eq!(d.poll(120 * MS), None, "19 ms held: not yet");
        assert_eq!(d.poll(121 * MS), Some(false));
        assert_eq!(d.poll(200 * MS), None, "one change reported once");
        // A 5 ms glitch high while pressed is no release.
        d.edge(edge(true, 300.0));
        d.edge(edge(false, 305.0));
        assert_eq!(d.poll(400 * MS), None);
        assert!(!d.level());
        // The release commits on the next edge if no poll came in between.
        d.edge(edge(true, 500.0));
        assert_eq!(d.edge(edge(false, 600.0)), Some(true));
    }

    #[test]
    fn buttons_toggle_record_and_mode_once_per_press() {
        let clock = FakeClock::default();
        let rec = FakeInput::new(&clock, true);
        let mode = FakeInput::new(&clock, true);
        let reset = FakeInput::new(&clock, false);
        let (qr, qm, qx) = (rec.queue(), mode.queue(), reset.queue());
        let mut panel = ButtonPanel::new(false, ButtonMode::Full);
        let hold = Duration::from_millis(20);
        panel.add(rec, ButtonRole::Record, true, hold).unwrap();
        panel.add(mode, ButtonRole::Mode, true, hold).unwrap();
        panel
            .add(reset, ButtonRole::ResetAdaptation, false, hold)
            .unwrap();
        let dup = FakeInput::new(&clock, true);
        assert!(panel.add(dup, ButtonRole::Mode, true, hold).is_err());
        // Record pressed twice (with bounces), mode once, reset (active high) once.
        for (l, t) in [
            (false, 10.0),
            (true, 10.3),
            (false, 10.6),
            (true, 200.0),
            (false, 400.0),
            (true, 401.0),
            (false, 401.5),
            (true, 600.0),
        ] {
            qr.borrow_mut().push_back(edge(l, t));
        }
        for (l, t) in [(false, 50.0), (true, 150.0)] {
            qm.borrow_mut().push_back(edge(l, t));
        }
        for (l, t) in [(true, 70.0), (false, 70.2), (true, 70.4), (false, 170.0)] {
            qx.borrow_mut().push_back(edge(l, t));
        }
        let mut events = Vec::new();
        // One poll per 10 ms "frame" for a second.
        for f in 0..100u64 {
            clock.set(f * 10 * MS);
            panel.poll(|e| events.push(e)).unwrap();
        }
        assert_eq!(
            events,
            [
                ButtonEvent::Record(true),
                ButtonEvent::Mode(ButtonMode::Photopic),
                ButtonEvent::ResetAdaptation,
                ButtonEvent::Record(false),
            ]
        );
        assert!(!panel.recording());
        assert_eq!(panel.mode(), ButtonMode::Photopic);
    }

    #[test]
    fn illuminator_pulses_cover_the_exposure_within_the_duty_limit() {
        let m = StrobeMode::Illuminator {
            lead: Duration::from_micros(200),
            max_duty: 0.5,
        };
        // 10 ms exposure at 30 fps: 10.2 ms high.
        assert_eq!(m.pulse_ns(0.010, 1.0 / 30.0), 10_200_000);
        // 30 ms exposure at 30 fps: capped at half of 33.3 ms.
        assert_eq!(m.pulse_ns(0.030, 1.0 / 30.0), 16_666_667);
        let s = StrobeMode::Sync {
            width: Duration::from_micros(50),
        };
        assert_eq!(s.pulse_ns(1.0, 0.1), 50_000);
        assert!(StrobeMode::Illuminator {
            lead: Duration::ZERO,
            max_duty: 1.5
        }
        .validate()
        .is_err());
        assert!(StrobeMode::Sync {
            width: Duration::ZERO
        }
        .validate()
        .is_err());
    }

    #[test]
    fn strobe_drives_the_line_per_exposure() {
        let clock = FakeClock::default();
        let pin = FakeOutput::new(&clock);
        let log = pin.log();
        let lost = pin.lost_switch();
        let mode = StrobeMode::Illuminator {
            lead: Duration::from_millis(1),
            max_duty: 0.8,
        };
        let mut s = Strobe::new(pin, mode).unwrap();
        // A bracket of 2, 8 and 40 ms at 20 fps (50 ms frames), polled every 0.5 ms.
        let exposures = [0.002, 0.008, 0.040];
        for (k, &e) in exposures.iter().enumerate() {
            let start = k as u64 * 50 * MS;
            clock.set(start);
            let until = s.begin(start, e, 0.05).unwrap();
            assert_eq!(until, start + mode.pulse_ns(e, 0.05));
            for step in 1..100u64 {
                clock.set(start + step * MS / 2);
                s.poll(clock.now()).unwrap();
            }
        }
        assert_eq!(s.pulses(), 3);
        let log = log.borrow();
        // Initial low, then a rise and a fall per exposure.
        assert_eq!(log.len(), 7);
        assert_eq!(log[0], (0, false));
        for k in 0..3 {
            let (rise, fall) = (log[1 + 2 * k], log[2 + 2 * k]);
            assert!(rise.1 && !fall.1);
            let width = fall.0 - rise.0;
            // Falls at the first poll at or after the end: within one 0.5 ms poll period.
            let want = mode.pulse_ns(exposures[k], 0.05);
            assert!(
                width >= want && width < want + MS / 2,
                "{k}: {width} vs {want}"
            );
        }
        // 40 ms + 1 ms lead is capped at 80% of 50 ms.
        assert_eq!(mode.pulse_ns(0.040, 0.05), 40 * MS);
        drop(log);
        lost.set(true);
        let e = s.begin(200 * MS, 0.01, 0.05).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::DeviceLost);
    }
}
