//! The libcamera backend (feature `libcamera`, crate `libcamera` 0.3): a [`FrameSource`] over
//! one raw stream (`StreamRole::Raw`) of a libcamera camera, with `ExposureTime` and
//! `AnalogueGain` set on every request, so each frame of a bracket is taken with exactly the
//! exposure its request asked for (and its metadata, which libcamera fills from the sensor,
//! is what the frame reports).
//!
//! - Formats: the mono raw ones (`R8`, `R10`, `R12`, `R14`, `R16`, unpacked or CSI-2 packed)
//!   and vendor codes named with `format=CODE=PACKING/BITS`; Bayer-only cameras fail with a
//!   clear message (the RGBP tile needs panchromatic sites). Options: [`CameraOptions`]
//!   (`libcamera:0?size=1320x736&cfa=SCF1WGWR&black=64`). Parsing is in [`super::formats`].
//! - Buffers: allocated and memory-mapped once at open; each completed request's buffer is cut
//!   to the plane's `bytesused` and unpacked into the caller's frame, then the request is
//!   refilled with the next bracket entry's controls and queued again. Auto exposure is off.
//! - Sequence numbers come from the frame metadata; gaps are drops. Frames whose metadata
//!   status is an error, and cancelled requests, are [`ErrorKind::FrameIncomplete`].
//!
//! Builds against Debian bookworm's libcamera 0.0.3 (crate 0.3.x is the last to support it).
//! Newer board images ship libcamera 0.4+, which needs crate 0.7: see `platform/README.md`.
//!
//! The camera manager, camera list and camera are leaked on open (a few hundred bytes per
//! open): the crate ties an acquired camera's lifetime to them, and libcamera allows one camera
//! manager per process anyway.

use super::formats::{
    libcamera_exposure_us, libcamera_gain, libcamera_layout, CameraOptions, DriverBuffer, FourCc,
    FourccSpec, FrameAssembler, FrameGeometry, PixelLayout,
};
use crate::source::{
    BracketEntry, BracketSchedule, ErrorKind, ErrorType, FrameFormat, FrameInfo, FrameSource,
    RawFrameBuf, SourceError, StreamStats,
};
use libcamera::camera::{ActiveCamera, Camera, CameraConfigurationStatus};
use libcamera::camera_manager::{CameraList, CameraManager};
use libcamera::controls::{AeEnable, AnalogueGain, ExposureTime, SensorTimestamp};
use libcamera::framebuffer::{AsFrameBuffer, FrameMetadataStatus};
use libcamera::framebuffer_allocator::{FrameBuffer, FrameBufferAllocator};
use libcamera::framebuffer_map::MemoryMappedFrameBuffer;
use libcamera::geometry::Size;
use libcamera::pixel_format::PixelFormat;
use libcamera::request::{Request, RequestStatus, ReuseFlag};
use libcamera::stream::{Stream, StreamRole};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError};
use std::time::Duration;

/// Exposure limits when the camera's own cannot be read (crate 0.3): 10 us is the shortest of
/// common CMOS sensors, 1 s a long night exposure most drivers still allow.
const EXPOSURE_RANGE_S: (f64, f64) = (10e-6, 1.0);
/// Requests in flight: enough to keep the sensor busy while one frame is unpacked.
const DEFAULT_BUFFERS: u32 = 4;
/// Longest wait for a frame: longer than the longest exposure plus readout a bracket uses.
const DEFAULT_TIMEOUT: Duration = Duration::from_secs(3);
/// Exposure and gain before the first bracket is set: 10 ms at unity gain, a typical indoor
/// start that the exposure controller then moves.
const START_ENTRY: BracketEntry = BracketEntry {
    exposure_s: 0.010,
    gain: 1.0,
};

/// What the libcamera backend needs: the camera and the source options ([`CameraOptions`]:
/// size, format, tile, levels, buffers, timeout).
#[derive(Debug, Clone, PartialEq)]
pub struct LibcameraConfig {
    /// The camera: its libcamera id (as `cam --list` prints) or its index in the list.
    pub id: String,
    /// Everything else.
    pub options: CameraOptions,
}

impl LibcameraConfig {
    /// Parses the text after `libcamera:`: `ID[?key=value&...]`.
    pub fn parse(text: &str) -> Result<LibcameraConfig, SourceError> {
        let (id, options) = CameraOptions::parse("libcamera", text)?;
        Ok(LibcameraConfig { id, options })
    }
}

/// What each request (by cookie) was queued with, and where its buffer is mapped.
#[derive(Debug, Clone, Copy)]
struct Slot {
    data: *const u8,
    len: usize,
    entry: BracketEntry,
    pos: u8,
    count: u8,
}

/// A streaming libcamera camera.
pub struct LibcameraCamera {
    camera: ActiveCamera<'static>,
    stream: Stream,
    completed: Receiver<Request>,
    slots: Vec<Slot>,
    id: String,
    asm: FrameAssembler,
    schedule: BracketSchedule,
    next_pos: usize,
    timeout: Duration,
}

// SAFETY: the camera, its requests and the mapped buffers are only touched through `&mut self`
// (one thread at a time); libcamera's Camera and Request may be used from any thread (their
// methods are documented thread-safe or thread-bound to the caller), and the mappings stay valid
// while the camera lives.
unsafe impl Send for LibcameraCamera {}

impl std::fmt::Debug for LibcameraCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LibcameraCamera")
            .field("id", &self.id)
            .field("geometry", self.asm.geometry())
            .field("stats", &self.asm.stats())
            .finish()
    }
}

fn err(kind: ErrorKind, m: impl Into<String>) -> SourceError {
    SourceError::new(kind, m)
}

impl LibcameraCamera {
    /// Opens and configures the camera's raw stream, maps its buffers and starts it with the
    /// default exposure (10 ms, unity gain) on every request.
    pub fn open(config: &LibcameraConfig) -> Result<LibcameraCamera, SourceError> {
        let opt = &config.options;
        let manager: &'static CameraManager =
            Box::leak(Box::new(CameraManager::new().map_err(|e| {
                err(
                    ErrorKind::DeviceLost,
                    format!("libcamera: cannot start the camera manager: {e}"),
                )
            })?));
        let list: &'static CameraList<'static> = Box::leak(Box::new(manager.cameras()));
        let camera: &'static Camera<'static> = Box::leak(Box::new(find_camera(list, &config.id)?));
        let id = camera.id().to_string();
        let mut active = camera.acquire().map_err(|e| {
            err(
                ErrorKind::DeviceLost,
                format!(
                    "libcamera {id}: cannot acquire the camera (in use by another program?): {e}"
                ),
            )
        })?;
        let mut cfgs = active
            .generate_configuration(&[StreamRole::Raw])
            .ok_or_else(|| {
                err(
                    ErrorKind::Unsupported,
                    format!("libcamera {id}: no raw stream"),
                )
            })?;
        let layout = {
            let sc = cfgs.get(0).ok_or_else(|| {
                err(
                    ErrorKind::Unsupported,
                    format!("libcamera {id}: no raw stream"),
                )
            })?;
            let formats = sc.formats();
            let pf = formats.pixel_formats();
            let mut offered = Vec::new();
            let mut layouts = Vec::new();
            for k in 0..pf.len() {
                if let Some(p) = pf.get(k) {
                    offered.push(FourCc::from_u32(p.fourcc()));
                    if let Some(l) = libcamera_layout(p.fourcc(), p.modifier(), &opt.extra_formats)
                    {
                        layouts.push((l, p));
                    }
                }
            }
            // libcamera names packing by modifier, not FourCC: rank the known layouts as the
            // user's extra formats so the chooser sees each one's own packing.
            let mut ranked = opt.clone();
            ranked.extra_formats = layouts
                .iter()
                .filter(|(l, _)| l.mosaic == super::formats::Mosaic::Mono)
                .map(|(l, _)| FourccSpec(*l))
                .collect();
            let chosen = match ranked.choose(&offered) {
                Ok(l) => l,
                // Nothing mono: say so with the layouts known (Bayer named as such).
                Err(e) => return Err(err(crate::Error::kind(&e), format!("libcamera {id}: {e}"))),
            };
            layouts
                .into_iter()
                .find(|(l, _)| l.fourcc == chosen.fourcc && l.mosaic == chosen.mosaic)
                .ok_or_else(|| err(ErrorKind::Other, format!("libcamera {id}: format lost")))?
        };
        let (layout, pixel_format): (PixelLayout, PixelFormat) = layout;
        {
            let mut sc = cfgs.get_mut(0).expect("checked above");
            sc.set_pixel_format(pixel_format);
            if let Some((width, height)) = opt.size {
                sc.set_size(Size { width, height });
            }
            sc.set_buffer_count(opt.buffers.unwrap_or(DEFAULT_BUFFERS));
        }
        match cfgs.validate() {
            CameraConfigurationStatus::Invalid => {
                return Err(err(
                    ErrorKind::Unsupported,
                    format!("libcamera {id}: the raw stream configuration is invalid"),
                ))
            }
            CameraConfigurationStatus::Valid | CameraConfigurationStatus::Adjusted => {}
        }
        let (size, stride) = {
            let sc = cfgs.get(0).expect("checked above");
            if sc.get_pixel_format() != pixel_format {
                return Err(err(
                    ErrorKind::Unsupported,
                    format!(
                        "libcamera {id}: the camera would not stream {}",
                        layout.fourcc
                    ),
                ));
            }
            (sc.get_size(), sc.get_stride())
        };
        if let Some((w, h)) = opt.size {
            if (size.width, size.height) != (w, h) {
                return Err(err(
                    ErrorKind::Unsupported,
                    format!(
                        "libcamera {id}: asked for {w}x{h}, the camera offers {}x{} in {}",
                        size.width, size.height, layout.fourcc
                    ),
                ));
            }
        }
        let geometry = FrameGeometry::new(
            layout,
            size.width as usize,
            size.height as usize,
            stride as usize,
        )?;
        let format = FrameFormat {
            width: geometry.width,
            height: geometry.height,
            bit_depth: layout.bit_depth,
            black_level: opt.black_level,
            white_level: opt.white_for(&layout),
            cfa: opt.cfa,
        };
        format.validate().map_err(|e| {
            err(
                ErrorKind::Unsupported,
                format!(
                    "libcamera {id}: black={} / white={} do not fit the stream's {} ({}-bit): {e}",
                    format.black_level, format.white_level, layout.fourcc, layout.bit_depth
                ),
            )
        })?;
        active
            .configure(&mut cfgs)
            .map_err(|e| err(ErrorKind::Other, format!("libcamera {id}: configure: {e}")))?;
        let stream = cfgs.get(0).and_then(|sc| sc.stream()).ok_or_else(|| {
            err(
                ErrorKind::Other,
                format!("libcamera {id}: no stream after configure"),
            )
        })?;
        let mut alloc = FrameBufferAllocator::new(&active);
        let buffers = alloc.alloc(&stream).map_err(|e| {
            err(
                ErrorKind::Other,
                format!("libcamera {id}: allocating buffers: {e}"),
            )
        })?;
        let schedule = BracketSchedule::new(&[START_ENTRY])?;
        let mut slots = Vec::with_capacity(buffers.len());
        let mut requests = Vec::with_capacity(buffers.len());
        for (k, fb) in buffers.into_iter().enumerate() {
            let mapped = MemoryMappedFrameBuffer::new(fb).map_err(|e| {
                err(
                    ErrorKind::Other,
                    format!("libcamera {id}: mapping a buffer: {e:?}"),
                )
            })?;
            let (data, len) = {
                let planes = mapped.data();
                let p = planes.first().ok_or_else(|| {
                    err(
                        ErrorKind::Other,
                        format!("libcamera {id}: a buffer without planes"),
                    )
                })?;
                (p.as_ptr(), p.len())
            };
            let mut req = active.create_request(Some(k as u64)).ok_or_else(|| {
                err(
                    ErrorKind::Other,
                    format!("libcamera {id}: creating a request"),
                )
            })?;
            req.add_buffer(&stream, mapped).map_err(|e| {
                err(
                    ErrorKind::Other,
                    format!("libcamera {id}: adding a buffer: {e}"),
                )
            })?;
            slots.push(Slot {
                data,
                len,
                entry: START_ENTRY,
                pos: 0,
                count: 1,
            });
            requests.push(req);
        }
        // The buffers hold the allocator alive (an Arc inside); this handle can go.
        drop(alloc);
        let (tx, completed) = sync_channel(requests.len());
        active.on_request_completed(move |req| {
            // The receiver is gone only while the camera is being dropped.
            let _ = tx.send(req);
        });
        active
            .start(None)
            .map_err(|e| err(ErrorKind::Other, format!("libcamera {id}: start: {e}")))?;
        let asm = FrameAssembler::new(geometry, format, format!("libcamera {id}"))?;
        let mut cam = LibcameraCamera {
            camera: active,
            stream,
            completed,
            slots,
            id,
            asm,
            schedule,
            next_pos: 0,
            timeout: opt.timeout.unwrap_or(DEFAULT_TIMEOUT),
        };
        for req in requests {
            cam.requeue(req)?;
        }
        Ok(cam)
    }

    /// The pixel format and line stride streamed.
    pub fn geometry(&self) -> &FrameGeometry {
        self.asm.geometry()
    }

    /// The exposure range brackets are kept in, seconds: crate 0.3 cannot read the camera's
    /// `ControlInfoMap`, so this is a fixed 10 us to 1 s; libcamera clamps to the sensor's
    /// own limits and each frame's metadata reports what it really got.
    pub fn exposure_range(&self) -> (f64, f64) {
        EXPOSURE_RANGE_S
    }

    /// Sets the next bracket entry's controls on `req` and queues it.
    fn requeue(&mut self, mut req: Request) -> Result<(), SourceError> {
        let pos = self.next_pos % self.schedule.len();
        self.next_pos = pos + 1;
        let entry = self.schedule.entries()[pos];
        let k = req.cookie() as usize;
        let c = req.controls_mut();
        let set = |r: Result<(), libcamera::control::ControlError>, what: &str| {
            r.map_err(|e| {
                err(
                    ErrorKind::Unsupported,
                    format!("libcamera: setting {what}: {e}"),
                )
            })
        };
        set(c.set(AeEnable(false)), "AeEnable")?;
        set(
            c.set(ExposureTime(libcamera_exposure_us(entry.exposure_s)?)),
            "ExposureTime",
        )?;
        set(
            c.set(AnalogueGain(libcamera_gain(entry.gain)?)),
            "AnalogueGain",
        )?;
        if let Some(s) = self.slots.get_mut(k) {
            s.entry = entry;
            s.pos = pos as u8;
            s.count = self.schedule.len() as u8;
        }
        self.camera.queue_request(req).map_err(|e| {
            err(
                ErrorKind::DeviceLost,
                format!("libcamera {}: queueing a request: {e}", self.id),
            )
        })
    }
}

/// The camera named by `id`: its libcamera id, or an index into the list.
fn find_camera(
    list: &'static CameraList<'static>,
    id: &str,
) -> Result<Camera<'static>, SourceError> {
    let n = list.len();
    for k in 0..n {
        if let Some(c) = list.get(k) {
            if c.id() == id {
                return Ok(c);
            }
        }
    }
    if let Ok(k) = id.trim().parse::<usize>() {
        if let Some(c) = list.get(k) {
            return Ok(c);
        }
    }
    let mut ids = String::new();
    for k in 0..n {
        if let Some(c) = list.get(k) {
            ids.push_str(&format!("{}{k}: {}", if k > 0 { ", " } else { "" }, c.id()));
        }
    }
    Err(err(
        ErrorKind::Other,
        if n == 0 {
            format!("libcamera camera {id:?} does not exist: libcamera finds no camera")
        } else {
            format!("libcamera camera {id:?} does not exist; cameras: {ids}")
        },
    ))
}

impl ErrorType for LibcameraCamera {
    type Error = SourceError;
}

impl FrameSource for LibcameraCamera {
    fn format(&self) -> FrameFormat {
        self.asm.format()
    }

    fn next_frame(&mut self, buf: &mut RawFrameBuf) -> Result<FrameInfo, SourceError> {
        buf.check_fits(&self.asm.format())?;
        let req = match self.completed.recv_timeout(self.timeout) {
            Ok(r) => r,
            Err(RecvTimeoutError::Timeout) => {
                return Err(err(
                    ErrorKind::Timeout,
                    format!("libcamera {}: no frame within {:?}", self.id, self.timeout),
                ))
            }
            Err(RecvTimeoutError::Disconnected) => {
                return Err(err(
                    ErrorKind::DeviceLost,
                    format!("libcamera {}: camera gone", self.id),
                ))
            }
        };
        let slot = match self.slots.get(req.cookie() as usize) {
            Some(s) => *s,
            None => {
                return Err(err(
                    ErrorKind::Other,
                    format!("libcamera {}: unknown request", self.id),
                ))
            }
        };
        let fb: Option<&MemoryMappedFrameBuffer<FrameBuffer>> = req.buffer(&self.stream);
        let (status, seq32, fb_ts, used) = match fb.and_then(|b| b.metadata()) {
            Some(m) => {
                let used = m.planes().get(0).map_or(0, |p| p.bytes_used as usize);
                (m.status(), m.sequence(), m.timestamp(), used)
            }
            None => (FrameMetadataStatus::Error, 0, 0, 0),
        };
        let damaged =
            req.status() != RequestStatus::Complete || status != FrameMetadataStatus::Success;
        // What the sensor did, from the request's metadata; the request's own settings if the
        // pipeline handler does not report them.
        let md = req.metadata();
        let entry = BracketEntry {
            exposure_s: md
                .get::<ExposureTime>()
                .map_or(slot.entry.exposure_s, |e| e.0 as f64 * 1e-6),
            gain: md
                .get::<AnalogueGain>()
                .map_or(slot.entry.gain, |g| g.0 as f64),
        };
        let ts = md
            .get::<SensorTimestamp>()
            .map_or(fb_ts, |t| t.0.max(0) as u64);
        // SAFETY: the buffer was mapped at open and stays mapped while the request (owned here,
        // completed: the device no longer writes it) and the camera live.
        let data = unsafe { std::slice::from_raw_parts(slot.data, slot.len) };
        let result = self.asm.accept(
            &DriverBuffer {
                data,
                bytesused: used,
                sequence: seq32,
                damaged,
                timestamp_ns: ts,
                entry,
                bracket: (slot.pos, slot.count),
            },
            buf,
        );
        let mut req = req;
        req.reuse(ReuseFlag::REUSE_BUFFERS);
        self.requeue(req)?;
        result
    }

    fn set_exposure(&mut self, exposure_s: f64) -> Result<(), SourceError> {
        let gain = self.schedule.entries()[0].gain;
        self.set_bracket(&BracketSchedule::single(exposure_s, gain)?)
    }

    fn set_gain(&mut self, gain: f64) -> Result<(), SourceError> {
        libcamera_gain(gain)?;
        let s = self.schedule;
        let mut e = [s.entries()[0]; crate::MAX_BRACKET];
        for (o, i) in e.iter_mut().zip(s.entries()) {
            *o = BracketEntry { gain, ..*i };
        }
        self.set_bracket(&BracketSchedule::new(&e[..s.len()])?)
    }

    fn set_bracket(&mut self, schedule: &BracketSchedule) -> Result<(), SourceError> {
        for e in schedule.entries() {
            libcamera_exposure_us(e.exposure_s)?;
            libcamera_gain(e.gain)?;
        }
        // Requests already queued keep their settings (and report them); new ones cycle.
        self.schedule = *schedule;
        self.next_pos = 0;
        Ok(())
    }

    fn stats(&self) -> StreamStats {
        self.asm.stats()
    }
}

impl Drop for LibcameraCamera {
    fn drop(&mut self) {
        // Stopping cancels the queued requests; errors cannot be reported from drop.
        let _ = self.camera.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_camera_that_does_not_exist_is_a_clear_error() {
        // No camera exists on CI machines: opening any id fails with a message naming it (or,
        // where libcamera cannot start at all, saying so), never a panic.
        let cfg = LibcameraConfig::parse("no-such-camera?size=64x48").unwrap();
        let e = LibcameraCamera::open(&cfg).unwrap_err();
        let m = e.to_string();
        eprintln!("{m}");
        assert!(
            m.contains("\"no-such-camera\" does not exist") || m.contains("camera manager"),
            "{m}"
        );
    }
}
