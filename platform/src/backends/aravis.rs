//! The Aravis GigE Vision camera backend (cargo feature `aravis`): an [`AravisCamera`] is a
//! [`FrameSource`] reading a GigE Vision camera through the system libaravis 0.8.
//!
//! - **Open by address**: an IPv4 address opens the camera directly (no broadcast discovery);
//!   anything else is an Aravis device id (`Vendor-Model-Serial`, found by Aravis' discovery). A
//!   unicast GVCP discovery packet is sent first, so an address where no camera answers fails
//!   within [`PROBE_TIMEOUT`] with a clear message instead of Aravis' multi-second retries.
//! - **Pixel formats**: Mono8/10/12/14/16, the packed Mono formats and the PFNC Sparse Color
//!   Filter #1 (`SCF1*`) formats where the camera offers them ([`super::pfnc`]); an `SCF1*`
//!   format brings its own CFA tile, a mono format takes the tile of the configuration (the
//!   camera's calibration). Formats without panchromatic sites (Bayer, RGB) are refused.
//! - **Transport**: an explicit GVSP packet size (no automatic adjustment), a pool of
//!   [`AravisConfig::buffers`] buffers sized once from the camera's payload, and zero-copy access:
//!   each frame is unpacked straight from the Aravis buffer into the caller's [`RawFrameBuf`],
//!   and the buffer goes back to the pool. No allocation per frame.
//! - **Exact per-frame exposure**: the camera runs in software-trigger mode. Before each
//!   trigger the exposure (and gain) of the frame's bracket entry is written, so every frame's
//!   exposure is known; the value reported in [`FrameInfo`] is the camera's read-back value
//!   (cameras quantise exposure to line times). One frame is in flight at a time: the frame rate
//!   is at most 1 / (exposure + readout + transfer + one GVCP round trip), the price of knowing
//!   each frame's exposure exactly.
//! - **Faults**: a damaged frame (missing packets, wrong size) is counted, returned to the pool
//!   and reported as [`ErrorKind::FrameIncomplete`]; the stream goes on. No frame within the
//!   timeout is [`ErrorKind::Timeout`] when the camera still answers a register read, and
//!   [`ErrorKind::DeviceLost`] when it does not (or when Aravis' heartbeat reports the control
//!   channel lost). After a loss, [`AravisCamera::reconnect`] reopens the camera with the same
//!   configuration (counters and bracket carry on); [`Backoff`] spaces the attempts.
//!   Sequence numbers count triggers, so a skipped frame leaves a gap. A buffer that started
//!   arriving before the current trigger (a late frame of an earlier, timed-out trigger) is
//!   recycled unseen; a frame that is later than the whole timeout *and* starts arriving after
//!   the next trigger cannot be told from that trigger's frame, which is why the timeout is
//!   generous (default 1 s beyond the exposure).
//! - **Telemetry**: [`StreamStats`] carries Aravis' completed / failed / underrun buffer
//!   counters and the GVSP missing and resent packet counts next to our own counts.

use crate::backends::pfnc::{self, PixelLayout};
use crate::source::{
    BracketEntry, BracketSchedule, Error, ErrorKind, ErrorType, FrameFormat, FrameInfo,
    FrameSource, RawFrameBuf, SourceError, StreamStats, MAX_BRACKET,
};
use aravis::glib;
use aravis::glib::prelude::*;
use aravis::prelude::*;
use aravis::{Buffer, BufferStatus, Camera, GvDevice, GvPacketSizeAdjustment, GvStream, Stream};
use mesopic_pipeline::{CfaTile, FrameMeta};
use std::net::{Ipv4Addr, SocketAddrV4, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The GigE Vision control port (GVCP), fixed by the standard.
pub const GVCP_PORT: u16 = 3956;
/// How long the unicast discovery probe waits for an answer: a camera on the local network
/// answers within milliseconds; one second covers a busy switch and a slow camera CPU.
pub const PROBE_TIMEOUT: Duration = Duration::from_millis(1000);
/// Probe packets sent within [`PROBE_TIMEOUT`]: UDP may drop one, three make a lost answer
/// unlikely.
const PROBE_TRIES: u32 = 3;
/// Default GVSP packet size, bytes (Aravis' own default): `GevSCPSPacketSize` counts the IP,
/// UDP and GVSP headers, so 1400 stays below a standard 1500-byte Ethernet MTU with room for a
/// VLAN tag or a tunnel. Jumbo-frame links can use up to ~9000 (fewer packets per frame).
pub const DEFAULT_PACKET_SIZE: u32 = 1400;
/// Default number of buffers in the pool: one being filled, one being converted, and slack for
/// late or incomplete frames awaiting their timeout.
pub const DEFAULT_BUFFERS: usize = 8;
/// Default frame timeout beyond the exposure time: covers readout and transfer of a full
/// frame on gigabit Ethernet (a 1.3 Mpixel 12-bit frame is ~20 ms) with a wide margin.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_millis(1000);
/// Default exposure before any bracket is set: 10 ms, a mid-range indoor exposure.
pub const DEFAULT_EXPOSURE_S: f64 = 0.01;
/// Longest frame timeout accepted: an hour covers any exposure a night sky needs; beyond it a
/// typo is likelier (and the deadline arithmetic stays far from overflow).
const MAX_TIMEOUT: Duration = Duration::from_secs(3600);
/// Largest pool accepted: beyond 64 buffers a typo is likelier than a need.
const MAX_BUFFERS: usize = 64;
/// Packet sizes accepted: 576 bytes is the smallest datagram every IPv4 host must accept;
/// 65,000 stays below the largest UDP datagram with room for the headers.
const PACKET_SIZE_RANGE: (u32, u32) = (576, 65_000);
/// Relative difference below which a requested exposure or gain counts as unchanged (and is
/// not written again): far below any camera's quantisation.
const SAME_VALUE: f64 = 1e-9;
/// The GigE Vision bootstrap register "Version" (address 0): readable on every camera by any
/// host, so a read tells whether the camera still answers.
const BOOTSTRAP_VERSION_REGISTER: u64 = 0x0000;
/// GVCP header key byte (every command starts with it).
const GVCP_KEY: u8 = 0x42;
/// GVCP flag bit: the command wants an acknowledge.
const GVCP_ACK_REQUIRED: u8 = 0x01;
/// GVCP DISCOVERY_CMD: every camera answers it, controlled or not, so it probes presence
/// without disturbing an application that controls the camera.
const GVCP_DISCOVERY_CMD: u16 = 0x0002;
/// GVCP DISCOVERY_ACK: the answer to [`GVCP_DISCOVERY_CMD`].
const GVCP_DISCOVERY_ACK: u16 = 0x0003;
/// Request id of our probe packets (any non-zero value; the reply echoes it).
const PROBE_REQUEST_ID: u16 = 0x6d65;

/// Everything needed to open a camera.
#[derive(Debug, Clone, PartialEq)]
pub struct AravisConfig {
    /// IPv4 address, or an Aravis device id.
    pub address: String,
    /// Frame size (from the sensor's top-left); `None` keeps the camera's current region.
    pub size: Option<(usize, usize)>,
    /// PFNC pixel format name; `None` takes the preferred format the camera offers
    /// ([`pfnc::choose`]).
    pub pixel_format: Option<String>,
    /// GVSP packet size in bytes, set explicitly (no automatic adjustment).
    pub packet_size: u32,
    /// Buffers in the pool (allocated once).
    pub buffers: usize,
    /// How long to wait for a frame beyond its exposure time.
    pub timeout: Duration,
    /// The tile of mono formats (the camera's mosaic); `SCF1*` formats bring their own.
    pub mono_cfa: CfaTile,
    /// DN of no light (the camera's black level offset).
    pub black_level: u16,
    /// Frame rate to program before switching to triggers (`None` leaves it). Some cameras
    /// (and Aravis' fake camera) only look for a trigger once per frame period.
    pub frame_rate: Option<f64>,
    /// Ask the camera to resend lost packets (GVSP resend); off for cameras that cannot.
    pub packet_resend: bool,
    /// The exposure cycle, one entry per frame.
    pub bracket: BracketSchedule,
}

impl AravisConfig {
    /// Defaults for a camera at `address`: its current region, the preferred pixel format,
    /// [`DEFAULT_PACKET_SIZE`], [`DEFAULT_BUFFERS`], [`DEFAULT_TIMEOUT`], the sparse default tile
    /// for mono formats, black 0, packet resend on, a fixed [`DEFAULT_EXPOSURE_S`] at unity gain.
    pub fn new(address: impl Into<String>) -> AravisConfig {
        AravisConfig {
            address: address.into(),
            size: None,
            pixel_format: None,
            packet_size: DEFAULT_PACKET_SIZE,
            buffers: DEFAULT_BUFFERS,
            timeout: DEFAULT_TIMEOUT,
            mono_cfa: CfaTile::default(),
            black_level: 0,
            frame_rate: None,
            packet_resend: true,
            bracket: BracketSchedule::single(DEFAULT_EXPOSURE_S, 1.0)
                .expect("the default exposure is valid"),
        }
    }

    /// Parses the text after `aravis:` on the command line: `ADDRESS[?KEY=VALUE&...]` with keys
    /// `size=WxH`, `format=PFNC_NAME`, `packet-size=BYTES`, `buffers=N`, `timeout-ms=MS`,
    /// `cfa=TILE`, `black=DN`, `fps=F`, `resend=on|off`.
    pub fn parse(text: &str) -> Result<AravisConfig, SourceError> {
        let bad = |m: String| SourceError::new(ErrorKind::Other, m);
        let (address, query) = match text.split_once('?') {
            Some((a, q)) => (a.trim(), Some(q)),
            None => (text.trim(), None),
        };
        if address.is_empty() {
            return Err(bad(format!(
                "aravis:{text}: expected a camera address (an IPv4 address or an Aravis device id)"
            )));
        }
        let mut c = AravisConfig::new(address);
        for kv in query
            .into_iter()
            .flat_map(|q| q.split('&'))
            .filter(|s| !s.is_empty())
        {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| bad(format!("aravis:{text}: option {kv:?} is not KEY=VALUE")))?;
            let num = |what: &str| -> Result<u64, SourceError> {
                v.trim().parse::<u64>().map_err(|_| {
                    bad(format!(
                        "aravis:{text}: {k}={v:?}: expected a whole number ({what})"
                    ))
                })
            };
            match k.trim() {
                "size" => {
                    let (w, h) = v
                        .split_once(['x', 'X'])
                        .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)))
                        .filter(|&(w, h): &(usize, usize)| w > 0 && h > 0)
                        .ok_or_else(|| {
                            bad(format!(
                                "aravis:{text}: size={v:?}: expected WxH, e.g. 1320x736"
                            ))
                        })?;
                    c.size = Some((w, h));
                }
                "format" => {
                    let l = pfnc::by_name(v).ok_or_else(|| {
                        bad(format!(
                            "aravis:{text}: format={v:?} is not a pixel format the RGBP pipeline \
                             can use (Mono8..Mono16, Mono10p/12p/12Packed, SCF1*)"
                        ))
                    })?;
                    c.pixel_format = Some(l.name.to_string());
                }
                "packet-size" => c.packet_size = u32::try_from(num("bytes")?).unwrap_or(u32::MAX),
                "buffers" => c.buffers = num("buffers")? as usize,
                "timeout-ms" => c.timeout = Duration::from_millis(num("milliseconds")?),
                "black" => {
                    c.black_level = u16::try_from(num("DN")?).map_err(|_| {
                        bad(format!("aravis:{text}: black={v}: expected 0 to 65535"))
                    })?
                }
                "cfa" => {
                    c.mono_cfa = CfaTile::parse(v)
                        .map_err(|e| bad(format!("aravis:{text}: cfa={v:?}: {e}")))?
                }
                "fps" => {
                    let f: f64 = v
                        .trim()
                        .parse()
                        .ok()
                        .filter(|f: &f64| f.is_finite() && *f > 0.0)
                        .ok_or_else(|| {
                            bad(format!(
                                "aravis:{text}: fps={v:?}: expected a positive number"
                            ))
                        })?;
                    c.frame_rate = Some(f);
                }
                "resend" => {
                    c.packet_resend = match v.trim() {
                        "on" => true,
                        "off" => false,
                        _ => {
                            return Err(bad(format!(
                                "aravis:{text}: resend={v:?}: expected on or off"
                            )))
                        }
                    }
                }
                other => {
                    return Err(bad(format!(
                        "aravis:{text}: unknown option {other:?}; expected size, format, \
                         packet-size, buffers, timeout-ms, cfa, black, fps or resend"
                    )))
                }
            }
        }
        c.validate()?;
        Ok(c)
    }

    /// Checks the values that need no camera.
    pub fn validate(&self) -> Result<(), SourceError> {
        let bad = |m: String| Err(SourceError::new(ErrorKind::Other, m));
        if !(PACKET_SIZE_RANGE.0..=PACKET_SIZE_RANGE.1).contains(&self.packet_size) {
            return bad(format!(
                "GVSP packet size {} bytes; expected {} to {}",
                self.packet_size, PACKET_SIZE_RANGE.0, PACKET_SIZE_RANGE.1
            ));
        }
        if !(2..=MAX_BUFFERS).contains(&self.buffers) {
            return bad(format!(
                "{} stream buffers; expected 2 to {MAX_BUFFERS}",
                self.buffers
            ));
        }
        if self.timeout.is_zero() || self.timeout > MAX_TIMEOUT {
            return bad(format!(
                "frame timeout {} ms; expected 1 ms to {} s",
                self.timeout.as_millis(),
                MAX_TIMEOUT.as_secs()
            ));
        }
        if let Some(name) = &self.pixel_format {
            if pfnc::by_name(name).is_none() {
                return bad(format!(
                    "pixel format {name:?} is not one the RGBP pipeline can use"
                ));
            }
        }
        Ok(())
    }
}

/// Delays between reconnection attempts: doubling from `initial` up to `max`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    /// Starts at `initial`, doubles per attempt, never exceeds `max`.
    pub fn new(initial: Duration, max: Duration) -> Backoff {
        Backoff {
            initial,
            max: max.max(initial),
            next: initial,
        }
    }

    /// The delay to wait before the next attempt (and doubles the one after).
    pub fn next_delay(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max);
        d
    }

    /// Back to the initial delay (after a success).
    pub fn reset(&mut self) {
        self.next = self.initial;
    }
}

impl Default for Backoff {
    /// 0.25 s doubling to 8 s: quick when a camera merely rebooted, gentle on a dead link.
    fn default() -> Backoff {
        Backoff::new(Duration::from_millis(250), Duration::from_secs(8))
    }
}

/// Sends a unicast GVCP discovery command to `ip` and waits up to [`PROBE_TIMEOUT`] for its
/// acknowledge. Returns the local address that reaches the camera (the interface Aravis must
/// use). Fails quickly when nothing listens (on the same host: an ICMP port-unreachable).
pub fn probe(ip: Ipv4Addr) -> Result<Ipv4Addr, SourceError> {
    let err = |m: String| SourceError::new(ErrorKind::DeviceLost, m);
    let target = SocketAddrV4::new(ip, GVCP_PORT);
    let sock = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0))
        .and_then(|s| s.connect(target).map(|_| s))
        .map_err(|e| err(format!("aravis:{ip}: no route to the camera: {e}")))?;
    let local = match sock.local_addr() {
        Ok(std::net::SocketAddr::V4(a)) => *a.ip(),
        _ => Ipv4Addr::UNSPECIFIED,
    };
    let id = PROBE_REQUEST_ID.to_be_bytes();
    let cmd = GVCP_DISCOVERY_CMD.to_be_bytes();
    let packet = [
        GVCP_KEY,
        GVCP_ACK_REQUIRED,
        cmd[0],
        cmd[1],
        0,
        0,
        id[0],
        id[1],
    ];
    let per_try = PROBE_TIMEOUT / PROBE_TRIES;
    sock.set_read_timeout(Some(per_try))
        .map_err(|e| err(format!("aravis:{ip}: {e}")))?;
    let mut reply = [0u8; 512];
    let started = Instant::now();
    for _ in 0..PROBE_TRIES {
        sock.send(&packet)
            .map_err(|e| err(format!("aravis:{ip}: cannot send to {target}: {e}")))?;
        match sock.recv(&mut reply) {
            Ok(n) if n >= 8 && u16::from_be_bytes([reply[2], reply[3]]) == GVCP_DISCOVERY_ACK => {
                return Ok(local);
            }
            // Another packet (an old reply): try again.
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => {
                return Err(err(format!(
                    "aravis:{ip}: no GigE Vision camera at {target} (nothing listens on the \
                     GVCP port)"
                )));
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(err(format!("aravis:{ip}: {target}: {e}"))),
        }
    }
    Err(err(format!(
        "aravis:{ip}: no GigE Vision camera answered at {target} within {:.1} s (check the \
         address, the cable, and that the camera is on this host's subnet)",
        started.elapsed().as_secs_f64()
    )))
}

/// What the camera actually applied for one bracket entry (read back once per change).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Applied {
    requested: BracketEntry,
    exposure_s: f64,
    gain: f64,
}

/// How gain reaches the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GainControl {
    /// SFNC `Gain` in dB: linear gain g is written as 20 log10 g.
    Decibel,
    /// No gain in known units (e.g. only a raw register): unity gain only.
    UnityOnly,
}

/// The open camera: Aravis objects that die together.
struct Link {
    camera: Camera,
    stream: Stream,
    lost: Arc<AtomicBool>,
}

/// A GigE Vision camera as a [`FrameSource`].
pub struct AravisCamera {
    config: AravisConfig,
    link: Option<Link>,
    layout: PixelLayout,
    format: FrameFormat,
    stride: usize,
    gain_control: GainControl,
    exposure_bounds_s: (f64, f64),
    bracket: BracketSchedule,
    /// Frames triggered since the stream started: the sequence number of the next frame.
    triggered: u64,
    /// Position of the next frame in the bracket.
    bracket_pos: usize,
    /// Last values written to the camera (to skip unchanged writes).
    written: Option<BracketEntry>,
    /// Read-back values per bracket position.
    applied: [Option<Applied>; MAX_BRACKET],
    stats: StreamStats,
    /// Transport counters of the links closed by reconnections.
    closed: StreamStats,
}

/// A glib error as a source error of `kind`, naming what failed.
fn gerr(kind: ErrorKind, what: &str, e: glib::Error) -> SourceError {
    SourceError::new(kind, format!("{what}: {}", e.message()))
}

impl AravisCamera {
    /// Opens the camera, programs format, size, packet size, software triggering and the
    /// bracket, allocates the buffer pool and starts acquisition.
    pub fn open(config: AravisConfig) -> Result<AravisCamera, SourceError> {
        config.validate()?;
        let (link, layout, format, stride, gain_control, bounds) = open_link(&config)?;
        let cam = AravisCamera {
            bracket: config.bracket,
            config,
            link: Some(link),
            layout,
            format,
            stride,
            gain_control,
            exposure_bounds_s: bounds,
            triggered: 0,
            bracket_pos: 0,
            written: None,
            applied: [None; MAX_BRACKET],
            stats: StreamStats::default(),
            closed: StreamStats::default(),
        };
        let b = cam.bracket;
        cam.check_bracket(&b)?;
        Ok(cam)
    }

    /// The PFNC pixel format in use.
    pub fn pixel_layout(&self) -> PixelLayout {
        self.layout
    }

    /// The exposure range of the camera, seconds (shortest, longest).
    pub fn exposure_range(&self) -> (f64, f64) {
        self.exposure_bounds_s
    }

    /// The configuration the camera was opened with.
    pub fn config(&self) -> &AravisConfig {
        &self.config
    }

    /// Changes how long [`FrameSource::next_frame`] waits for a frame beyond its exposure.
    pub fn set_timeout(&mut self, timeout: Duration) -> Result<(), SourceError> {
        let config = AravisConfig {
            timeout,
            ..self.config.clone()
        };
        config.validate()?;
        self.config.timeout = timeout;
        Ok(())
    }

    /// True while the camera is open and has not been lost.
    pub fn is_connected(&self) -> bool {
        self.link
            .as_ref()
            .is_some_and(|l| !l.lost.load(Ordering::Relaxed))
    }

    /// One reconnection attempt after [`ErrorKind::DeviceLost`]: closes what is left of the old
    /// connection, probes the address and reopens the camera with the same configuration. The
    /// bracket, the sequence numbers and the counters carry on. The frame geometry must come
    /// back the same (else an error: the caller's buffers were made for it). Callers space
    /// attempts with [`Backoff`].
    pub fn reconnect(&mut self) -> Result<(), SourceError> {
        self.close_link();
        let (link, layout, format, stride, gain_control, bounds) = open_link(&self.config)?;
        if format != self.format {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!(
                    "aravis:{}: the camera came back with {}x{} {} frames, it delivered {}x{} \
                     before",
                    self.config.address,
                    format.width,
                    format.height,
                    layout.name,
                    self.format.width,
                    self.format.height
                ),
            ));
        }
        self.link = Some(link);
        self.layout = layout;
        self.stride = stride;
        self.gain_control = gain_control;
        self.exposure_bounds_s = bounds;
        self.written = None;
        self.applied = [None; MAX_BRACKET];
        Ok(())
    }

    /// Keeps the transport counters of the link and drops it (its threads stop, its buffers are
    /// freed).
    fn close_link(&mut self) {
        if let Some(link) = self.link.take() {
            let t = transport_stats(&link.stream);
            add_transport(&mut self.closed, &t);
            if !link.lost.load(Ordering::Relaxed) {
                // A live camera is told to stop, and the link closes here.
                let _ = link.camera.stop_acquisition();
                return;
            }
            // Closing a lost link blocks for seconds (Aravis tries to leave control of the
            // silent camera, through its GVCP retries): close it on a thread of its own so a
            // reconnection or the program's exit does not wait. The objects are Send.
            let reaper = std::thread::Builder::new().name("aravis-close".into());
            // Should no thread be had, the closure and the link are dropped here instead.
            let _ = reaper.spawn(move || drop(link));
        }
    }

    /// A failed control access: [`ErrorKind::DeviceLost`] when the camera did not answer (the
    /// link is then marked lost), [`ErrorKind::Other`] for anything else (e.g. a refused value).
    fn control_error(&self, what: &str, e: glib::Error) -> SourceError {
        let silent = e.matches(aravis::DeviceError::Timeout)
            || e.matches(aravis::DeviceError::NotConnected)
            || e.matches(aravis::DeviceError::TransferError);
        let addr = &self.config.address;
        if silent {
            self.lost(format!(
                "aravis:{addr}: the camera stopped answering ({what}: {})",
                e.message()
            ))
        } else {
            SourceError::new(
                ErrorKind::Other,
                format!("aravis:{addr}: {what}: {}", e.message()),
            )
        }
    }

    fn lost(&self, what: String) -> SourceError {
        if let Some(l) = &self.link {
            l.lost.store(true, Ordering::Relaxed);
        }
        SourceError::new(ErrorKind::DeviceLost, what)
    }

    fn check_bracket(&self, b: &BracketSchedule) -> Result<(), SourceError> {
        for e in b.entries() {
            if self.gain_control == GainControl::UnityOnly && (e.gain - 1.0).abs() > SAME_VALUE {
                return Err(SourceError::new(
                    ErrorKind::Unsupported,
                    format!(
                        "aravis:{}: gain {} requested, but the camera has no Gain feature in \
                         dB (only unity gain can be used)",
                        self.config.address, e.gain
                    ),
                ));
            }
            let (lo, hi) = self.exposure_bounds_s;
            if e.exposure_s < lo * (1.0 - SAME_VALUE) || e.exposure_s > hi * (1.0 + SAME_VALUE) {
                return Err(SourceError::new(
                    ErrorKind::Other,
                    format!(
                        "aravis:{}: exposure {} s is outside the camera's {lo} to {hi} s",
                        self.config.address, e.exposure_s
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Writes the exposure and gain of bracket position `pos` (if they differ from the last
    /// written) and returns what the camera applied.
    fn apply(&mut self, pos: usize) -> Result<Applied, SourceError> {
        let entry = self.bracket.entries()[pos];
        let link = self.link.as_ref().ok_or_else(|| self.not_open())?;
        let same = |a: f64, b: f64| (a - b).abs() <= SAME_VALUE * a.abs().max(b.abs());
        let cached = self.applied[pos].filter(|a| a.requested == entry);
        let w = self.written;
        if w.is_none_or(|w| !same(w.exposure_s, entry.exposure_s)) {
            link.camera
                .set_exposure_time(entry.exposure_s * 1e6)
                .map_err(|e| self.control_error("setting the exposure", e))?;
        }
        if self.gain_control == GainControl::Decibel && w.is_none_or(|w| !same(w.gain, entry.gain))
        {
            link.camera
                .set_gain(20.0 * entry.gain.log10())
                .map_err(|e| self.control_error("setting the gain", e))?;
        }
        self.written = Some(entry);
        if let Some(a) = cached {
            return Ok(a);
        }
        // First use of this entry: read back what the camera made of it.
        let exposure_s = link
            .camera
            .exposure_time()
            .map_err(|e| self.control_error("reading the exposure back", e))?
            / 1e6;
        if !(exposure_s.is_finite() && exposure_s > 0.0) {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!(
                    "aravis:{}: the camera reports an exposure of {exposure_s} s after {} s was \
                     set",
                    self.config.address, entry.exposure_s
                ),
            ));
        }
        let gain = match self.gain_control {
            GainControl::Decibel => {
                let db = link
                    .camera
                    .gain()
                    .map_err(|e| self.control_error("reading the gain back", e))?;
                10f64.powf(db / 20.0)
            }
            GainControl::UnityOnly => 1.0,
        };
        if !(gain.is_finite() && gain > 0.0) {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!(
                    "aravis:{}: the camera reports a gain of {gain} after {} was set",
                    self.config.address, entry.gain
                ),
            ));
        }
        let a = Applied {
            requested: entry,
            exposure_s,
            gain,
        };
        self.applied[pos] = Some(a);
        Ok(a)
    }

    fn not_open(&self) -> SourceError {
        SourceError::new(
            ErrorKind::DeviceLost,
            format!(
                "aravis:{}: the camera is not connected (reconnect first)",
                self.config.address
            ),
        )
    }

    /// After a timeout: does the camera still answer a register read?
    fn answers(&self) -> bool {
        let Some(link) = &self.link else {
            return false;
        };
        if link.lost.load(Ordering::Relaxed) {
            return false;
        }
        match link.camera.device() {
            Some(d) => d.read_register(BOOTSTRAP_VERSION_REGISTER).is_ok(),
            None => false,
        }
    }

    /// Converts one popped buffer into `buf`; the buffer is always returned to the pool.
    fn convert(&mut self, buffer: Buffer, buf: &mut RawFrameBuf) -> Result<u64, SourceError> {
        let result = self.convert_inner(&buffer, buf);
        if let Some(link) = &self.link {
            link.stream.push_buffer(buffer);
        }
        result
    }

    fn convert_inner(&self, buffer: &Buffer, buf: &mut RawFrameBuf) -> Result<u64, SourceError> {
        let incomplete = |m: String| SourceError::new(ErrorKind::FrameIncomplete, m);
        let status = buffer.status();
        if status != BufferStatus::Success {
            return Err(incomplete(format!(
                "aravis:{}: frame {} arrived damaged ({status:?}); skipped",
                self.config.address,
                buffer.frame_id()
            )));
        }
        let (w, h) = (buffer.image_width(), buffer.image_height());
        let code = buffer.image_pixel_format().raw();
        if w as usize != self.format.width
            || h as usize != self.format.height
            || code != self.layout.code
        {
            return Err(incomplete(format!(
                "aravis:{}: frame {} is {w}x{h} pixel format {code:#010x}, expected {}x{} {}; \
                 skipped",
                self.config.address,
                buffer.frame_id(),
                self.format.width,
                self.format.height,
                self.layout.name
            )));
        }
        let mut size: usize = 0;
        // SAFETY: `buffer` is a live ArvBuffer (we hold a reference); the returned pointer and
        // size describe its image part, valid until the buffer is pushed back to the stream,
        // which happens only after this borrow ends (in `convert`).
        let bytes: &[u8] = unsafe {
            let p = aravis_sys::arv_buffer_get_image_data(buffer.as_ptr(), &mut size);
            if p.is_null() || size == 0 {
                &[]
            } else {
                std::slice::from_raw_parts(p as *const u8, size)
            }
        };
        let (pad_x, _) = buffer.image_padding();
        let stride = self.layout.row_bytes(self.format.width) + pad_x.max(0) as usize;
        let stride = stride.max(self.stride);
        pfnc::unpack(
            &self.layout,
            bytes,
            self.format.width,
            self.format.height,
            stride,
            buf.data_mut(),
        )
        .map_err(|e| incomplete(format!("aravis:{}: {e}; skipped", self.config.address)))?;
        let ts = buffer.timestamp();
        Ok(if ts != 0 {
            ts
        } else {
            buffer.system_timestamp()
        })
    }
}

/// The counters of a stream: Aravis' buffer counts and the GVSP packet counts.
fn transport_stats(stream: &Stream) -> StreamStats {
    let (completed, failed, underruns) = stream.statistics();
    let (resent, missing) = stream
        .downcast_ref::<GvStream>()
        .map_or((0, 0), |g| g.statistics());
    StreamStats {
        transport_completed: completed,
        transport_failed: failed,
        transport_underruns: underruns,
        missing_packets: missing,
        resent_packets: resent,
        ..StreamStats::default()
    }
}

fn add_transport(total: &mut StreamStats, t: &StreamStats) {
    total.transport_completed += t.transport_completed;
    total.transport_failed += t.transport_failed;
    total.transport_underruns += t.transport_underruns;
    total.missing_packets += t.missing_packets;
    total.resent_packets += t.resent_packets;
}

type Opened = (
    Link,
    PixelLayout,
    FrameFormat,
    usize,
    GainControl,
    (f64, f64),
);

/// Opens and programs the camera; see [`AravisCamera::open`].
fn open_link(config: &AravisConfig) -> Result<Opened, SourceError> {
    let addr = config.address.trim();
    let other =
        |what: &str, e: glib::Error| gerr(ErrorKind::Other, &format!("aravis:{addr}: {what}"), e);
    let camera = match addr.parse::<Ipv4Addr>() {
        Ok(ip) => {
            let local = probe(ip)?;
            let iface = gio::InetAddress::from_string(&local.to_string()).ok_or_else(|| {
                SourceError::new(
                    ErrorKind::Other,
                    format!("aravis:{addr}: bad interface {local}"),
                )
            })?;
            let dev = gio::InetAddress::from_string(&ip.to_string()).ok_or_else(|| {
                SourceError::new(ErrorKind::Other, format!("aravis:{addr}: bad address"))
            })?;
            let gv = GvDevice::new(&iface, &dev).map_err(|e| {
                gerr(
                    ErrorKind::DeviceLost,
                    &format!("aravis:{addr}: opening the camera"),
                    e,
                )
            })?;
            Camera::with_device(&gv).map_err(|e| other("opening the camera", e))?
        }
        Err(_) => Camera::new(Some(addr)).map_err(|e| {
            gerr(
                ErrorKind::DeviceLost,
                &format!("aravis:{addr}: no camera with this device id (Aravis discovery)"),
                e,
            )
        })?,
    };
    if !camera.is_gv_device() {
        return Err(SourceError::new(
            ErrorKind::Unsupported,
            format!(
                "aravis:{addr}: not a GigE Vision camera (this backend drives GigE Vision only)"
            ),
        ));
    }
    // A camera left streaming by a crashed run would refuse format changes.
    let _ = camera.stop_acquisition();

    // Pixel format.
    let offered: Vec<String> = camera
        .dup_available_pixel_formats_as_strings()
        .map_err(|e| other("listing the pixel formats", e))?
        .iter()
        .map(|s| s.to_string())
        .collect();
    let layout = match &config.pixel_format {
        Some(name) => {
            let l = pfnc::by_name(name).ok_or_else(|| {
                SourceError::new(
                    ErrorKind::Unsupported,
                    format!("aravis:{addr}: pixel format {name:?} unknown"),
                )
            })?;
            if !offered.iter().any(|o| o.eq_ignore_ascii_case(l.name)) {
                return Err(SourceError::new(
                    ErrorKind::Unsupported,
                    format!(
                        "aravis:{addr}: the camera does not offer pixel format {}; it offers {offered:?}",
                        l.name
                    ),
                ));
            }
            l
        }
        None => pfnc::choose(&offered)
            .map_err(|m| SourceError::new(ErrorKind::Unsupported, format!("aravis:{addr}: {m}")))?,
    };
    camera
        .set_pixel_format_from_string(layout.name)
        .map_err(|e| other(&format!("setting pixel format {}", layout.name), e))?;

    // Region.
    if let Some((w, h)) = config.size {
        let (wb, hb) = (camera.width_bounds(), camera.height_bounds());
        camera.set_region(0, 0, w as i32, h as i32).map_err(|e| {
            other(
                &format!(
                    "setting the size {w}x{h} (the camera allows widths {:?}, heights {:?})",
                    wb.ok(),
                    hb.ok()
                ),
                e,
            )
        })?;
    }
    let (_, _, rw, rh) = camera
        .region()
        .map_err(|e| other("reading the frame size", e))?;
    let (width, height) = (rw.max(0) as usize, rh.max(0) as usize);
    if let Some((w, h)) = config.size {
        if (w, h) != (width, height) {
            return Err(SourceError::new(
                ErrorKind::Unsupported,
                format!("aravis:{addr}: asked for {w}x{h} frames, the camera set {width}x{height}"),
            ));
        }
    }
    let cfa = layout.cfa(config.mono_cfa);
    if width == 0 || height == 0 || width % cfa.size() != 0 || height % cfa.size() != 0 {
        return Err(SourceError::new(
            ErrorKind::Unsupported,
            format!(
                "aravis:{addr}: {width}x{height} frames do not hold whole {n}x{n} CFA tiles; set a \
                 size that is a multiple of {n}",
                n = cfa.size()
            ),
        ));
    }
    let format = FrameFormat {
        width,
        height,
        bit_depth: layout.bit_depth,
        black_level: config.black_level,
        white_level: layout.white_level(),
        cfa,
    };
    format
        .validate()
        .map_err(|e| SourceError::new(ErrorKind::Other, format!("aravis:{addr}: {e}")))?;

    // Transport: an explicit packet size, never adjusted behind our back.
    camera.gv_set_packet_size_adjustment(GvPacketSizeAdjustment::Never);
    camera
        .gv_set_packet_size(config.packet_size as i32)
        .map_err(|e| {
            other(
                &format!("setting the GVSP packet size {}", config.packet_size),
                e,
            )
        })?;
    let ps = camera
        .gv_get_packet_size()
        .map_err(|e| other("reading the GVSP packet size", e))?;
    if ps != config.packet_size {
        return Err(SourceError::new(
            ErrorKind::Unsupported,
            format!(
                "aravis:{addr}: asked for {}-byte GVSP packets, the camera set {ps}",
                config.packet_size
            ),
        ));
    }

    // Frame rate first: Aravis' set_frame_rate switches triggering off.
    if let Some(f) = config.frame_rate {
        camera
            .set_frame_rate(f)
            .map_err(|e| other(&format!("setting the frame rate {f}"), e))?;
    }
    // Software trigger: the exposure of every frame is set before its trigger.
    let device = camera
        .device()
        .ok_or_else(|| SourceError::new(ErrorKind::Other, format!("aravis:{addr}: no device")))?;
    if !device
        .is_feature_available("TriggerSoftware")
        .unwrap_or(false)
    {
        return Err(SourceError::new(
            ErrorKind::Unsupported,
            format!(
                "aravis:{addr}: the camera has no software trigger (TriggerSoftware); exact \
                 per-frame exposure needs one"
            ),
        ));
    }
    camera
        .set_acquisition_mode(aravis::AcquisitionMode::Continuous)
        .map_err(|e| other("setting continuous acquisition", e))?;
    camera
        .set_trigger("Software")
        .map_err(|e| other("switching to software triggering", e))?;
    let _ = camera.set_exposure_time_auto(aravis::Auto::Off);
    let _ = camera.set_gain_auto(aravis::Auto::Off);
    let (lo, hi) = camera
        .exposure_time_bounds()
        .map_err(|e| other("reading the exposure range", e))?;
    // SFNC Gain is in dB; a camera with only a raw gain register has no known unit.
    let gain_control = if device.is_feature_available("Gain").unwrap_or(false) {
        GainControl::Decibel
    } else {
        GainControl::UnityOnly
    };

    // Stream and buffer pool, sized once from the payload.
    let payload = camera
        .payload()
        .map_err(|e| other("reading the payload size", e))? as usize;
    let stream = camera
        .create_stream()
        .map_err(|e| other("creating the stream", e))?;
    if let Some(g) = stream.downcast_ref::<GvStream>() {
        g.set_packet_resend(if config.packet_resend {
            aravis::GvStreamPacketResend::Always
        } else {
            aravis::GvStreamPacketResend::Never
        });
    }
    for _ in 0..config.buffers {
        stream.push_buffer(Buffer::new_allocate(payload));
    }
    let lost = Arc::new(AtomicBool::new(false));
    let flag = lost.clone();
    device.connect_control_lost(move |_| flag.store(true, Ordering::Relaxed));
    camera
        .start_acquisition()
        .map_err(|e| other("starting the acquisition", e))?;
    let stride = layout.row_bytes(width);
    Ok((
        Link {
            camera,
            stream,
            lost,
        },
        layout,
        format,
        stride,
        gain_control,
        (lo / 1e6, hi / 1e6),
    ))
}

impl Drop for AravisCamera {
    fn drop(&mut self) {
        self.close_link();
    }
}

impl ErrorType for AravisCamera {
    type Error = SourceError;
}

impl FrameSource for AravisCamera {
    fn format(&self) -> FrameFormat {
        self.format
    }

    fn next_frame(&mut self, buf: &mut RawFrameBuf) -> Result<FrameInfo, SourceError> {
        buf.check_fits(&self.format)?;
        if !self.is_connected() {
            return Err(self.not_open());
        }
        // Late buffers of an earlier, timed-out trigger: back to the pool, unseen.
        {
            let link = self.link.as_ref().ok_or_else(|| self.not_open())?;
            while let Some(b) = link.stream.try_pop_buffer() {
                link.stream.push_buffer(b);
            }
        }
        let pos = self.bracket_pos;
        let applied = self.apply(pos)?;
        let sequence = self.triggered;
        let trigger_us = glib::real_time();
        {
            let link = self.link.as_ref().ok_or_else(|| self.not_open())?;
            if let Err(e) = link.camera.software_trigger() {
                return Err(self.control_error("triggering a frame", e));
            }
        }
        self.triggered += 1;
        self.bracket_pos = (pos + 1) % self.bracket.len();
        // The exposure was checked finite and positive when read back; the sum stays far from
        // overflow (the timeout is capped at MAX_TIMEOUT).
        let exposure = Duration::try_from_secs_f64(applied.exposure_s).unwrap_or(MAX_TIMEOUT);
        let wait = self.config.timeout + exposure.min(MAX_TIMEOUT);
        let deadline = Instant::now() + wait;
        let buffer = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let link = self.link.as_ref().ok_or_else(|| self.not_open())?;
            match link.stream.timeout_pop_buffer(left.as_micros() as u64) {
                // Started arriving before our trigger: an earlier frame's; recycle it.
                Some(b) if (b.system_timestamp() / 1000) < trigger_us as u64 => {
                    link.stream.push_buffer(b)
                }
                Some(b) => break b,
                None => {
                    self.stats.dropped += 1;
                    if link.lost.load(Ordering::Relaxed) || !self.answers() {
                        return Err(self.lost(format!(
                            "aravis:{}: the camera stopped answering (no frame within {:.1} s, \
                             no reply to a register read)",
                            self.config.address,
                            wait.as_secs_f64()
                        )));
                    }
                    return Err(SourceError::new(
                        ErrorKind::Timeout,
                        format!(
                            "aravis:{}: no frame within {:.1} s of the trigger (the camera still \
                             answers)",
                            self.config.address,
                            wait.as_secs_f64()
                        ),
                    ));
                }
            }
        };
        match self.convert(buffer, buf) {
            Ok(timestamp_ns) => {
                buf.set_frame_fields(self.format, pos as u8)?;
                self.stats.delivered += 1;
                self.stats.last_sequence = Some(sequence);
                Ok(FrameInfo {
                    meta: FrameMeta {
                        sequence,
                        timestamp_ns,
                        exposure_s: applied.exposure_s,
                        analogue_gain: applied.gain,
                    },
                    bracket_index: pos as u8,
                    bracket_count: self.bracket.len() as u8,
                })
            }
            Err(e) => {
                if e.kind() == ErrorKind::FrameIncomplete {
                    self.stats.incomplete += 1;
                }
                Err(e)
            }
        }
    }

    fn set_exposure(&mut self, exposure_s: f64) -> Result<(), SourceError> {
        let gain = self.bracket.entries()[0].gain;
        let b = BracketSchedule::single(exposure_s, gain)?;
        self.set_bracket(&b)
    }

    fn set_gain(&mut self, gain: f64) -> Result<(), SourceError> {
        let mut entries = [BracketEntry {
            exposure_s: 0.0,
            gain,
        }; MAX_BRACKET];
        let n = self.bracket.len();
        for (e, old) in entries.iter_mut().zip(self.bracket.entries()) {
            e.exposure_s = old.exposure_s;
        }
        let b = BracketSchedule::new(&entries[..n])?;
        self.set_bracket(&b)
    }

    fn set_bracket(&mut self, schedule: &BracketSchedule) -> Result<(), SourceError> {
        self.check_bracket(schedule)?;
        self.bracket = *schedule;
        self.bracket_pos = 0;
        self.applied = [None; MAX_BRACKET];
        Ok(())
    }

    fn stats(&self) -> StreamStats {
        let mut s = self.stats;
        add_transport(&mut s, &self.closed);
        if let Some(l) = &self.link {
            add_transport(&mut s, &transport_stats(&l.stream));
        }
        s
    }

    fn reconnect(&mut self) -> Result<bool, SourceError> {
        AravisCamera::reconnect(self).map(|()| true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_text_parses_or_names_the_problem() {
        let c = AravisConfig::parse("127.0.0.1?size=64x48&format=mono16&packet-size=8000&fps=50")
            .unwrap();
        assert_eq!(c.address, "127.0.0.1");
        assert_eq!(c.size, Some((64, 48)));
        assert_eq!(c.pixel_format.as_deref(), Some("Mono16"));
        assert_eq!(c.packet_size, 8000);
        assert_eq!(c.frame_rate, Some(50.0));
        assert_eq!(AravisConfig::parse("Aravis-Fake-GV01").unwrap().size, None);
        for (bad, needle) in [
            ("", "expected a camera address"),
            ("1.2.3.4?size=64", "expected WxH"),
            ("1.2.3.4?format=BayerRG8", "BayerRG8"),
            ("1.2.3.4?packet-size=100", "packet size 100"),
            ("1.2.3.4?buffers=1", "1 stream buffers"),
            ("1.2.3.4?colour=red", "unknown option \"colour\""),
            ("1.2.3.4?resend=maybe", "on or off"),
            ("1.2.3.4?black=70000", "0 to 65535"),
            ("1.2.3.4?timeout-ms=0", "timeout 0 ms"),
            ("1.2.3.4?timeout-ms=99999999999", "1 ms to 3600 s"),
            ("1.2.3.4?packet-size=99999999999", "packet size 4294967295"),
            ("1.2.3.4?cfa=RGGB", "no P site"),
            ("1.2.3.4?size", "not KEY=VALUE"),
        ] {
            let e = AravisConfig::parse(bad).unwrap_err();
            assert!(e.to_string().contains(needle), "{bad}: {e}");
        }
    }

    #[test]
    fn backoff_doubles_up_to_its_cap_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_millis(500));
        let d: Vec<u128> = (0..5).map(|_| b.next_delay().as_millis()).collect();
        assert_eq!(d, [100, 200, 400, 500, 500]);
        b.reset();
        assert_eq!(b.next_delay().as_millis(), 100);
    }

    #[test]
    fn probing_a_port_nobody_listens_on_fails_fast() {
        // 127.0.0.1:3956 is free unless a (fake) camera runs: then skip this check.
        if UdpSocket::bind(("127.0.0.1", GVCP_PORT)).is_err() {
            return;
        }
        let t = Instant::now();
        let e = probe(Ipv4Addr::LOCALHOST).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::DeviceLost);
        assert!(e.to_string().contains("3956"), "{e}");
        assert!(t.elapsed() < PROBE_TIMEOUT + Duration::from_millis(200));
    }
}
