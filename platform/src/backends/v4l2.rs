//! The V4L2 backend (feature `v4l2`, crate `v4l`): a [`FrameSource`] over a `/dev/videoN`
//! capture device, mmap streaming of a raw mono format (`Y16 `, `Y14 `, `Y12 `, `Y10 `, `GREY`,
//! the CSI-2 packed `Y10P`/`Y12P`/`Y14P`, and vendor FourCCs named with `format=CODE=PACKING/BITS`),
//! over which the sensor's RGBP tile (`cfa=`, default SCF1WGWR) is laid. Options:
//! [`CameraOptions`] (`v4l2:/dev/video0?size=1320x736&black=64&format=Y12`).
//!
//! - **Single-planar only**: the `v4l` crate streams `V4L2_BUF_TYPE_VIDEO_CAPTURE` buffers. A
//!   device that only offers the multi-planar API (`V4L2_CAP_VIDEO_CAPTURE_MPLANE`, e.g. many
//!   SoC ISPs such as the Raspberry Pi's unicam/rp1-cfe) fails to open with a message saying so;
//!   use the libcamera backend for those.
//! - Each buffer is cut to its `bytesused` and unpacked line by line at the driver's
//!   `bytesperline` into the caller's buffer ([`FrameGeometry::unpack`]); buffers flagged
//!   `V4L2_BUF_FLAG_ERROR` or shorter than a frame are skipped as
//!   [`ErrorKind::FrameIncomplete`]; gaps in the driver's sequence numbers count as drops.
//! - Exposure and gain through `V4L2_CID_EXPOSURE_ABSOLUTE` (or `V4L2_CID_EXPOSURE` with a known
//!   line time) and `V4L2_CID_ANALOGUE_GAIN` (or `V4L2_CID_GAIN`), auto exposure and auto gain
//!   switched off. V4L2 reports no per-frame exposure, so a bracket is programmed
//!   `control-delay` frames (default 2) ahead and each frame is tagged with what was
//!   programmed for it ([`ControlDelay`]); that is exact only if the driver applies controls
//!   with that fixed delay (libcamera's per-request controls are exact by construction).
//!
//! All parsing is in [`super::formats`], tested in every build; this file is the device glue.

use super::formats::{
    check_capture_caps, cid, pick_controls, CameraOptions, ControlDelay, ControlDesc, DriverBuffer,
    ExposureControls, FourCc, FrameAssembler, FrameGeometry, PixelLayout,
};
use crate::source::{
    BracketEntry, BracketSchedule, ErrorKind, ErrorType, FrameFormat, FrameInfo, FrameSource,
    RawFrameBuf, SourceError, StreamStats,
};
use std::io;
use std::path::{Path, PathBuf};
use std::time::Duration;
use v4l::buffer::{Flags as BufFlags, Type};
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::Device;

/// Driver buffers in the mmap ring: one being read, one being filled, two in reserve for a
/// late reader (more only adds latency).
const DEFAULT_BUFFERS: u32 = 4;
/// Longest wait for a frame: longer than the longest exposure plus readout a bracket uses.
const DEFAULT_TIMEOUT: Duration = Duration::from_secs(3);
/// Frames from setting a control to a frame taken with it: two for most sensor drivers (the
/// setting lands in the next frame's registers, which applies one frame later).
const DEFAULT_CONTROL_DELAY: usize = 2;
/// `ENODEV`: the device was unplugged.
const ENODEV: i32 = 19;
/// `ENXIO`: no such device or address (a device node whose driver is gone).
const ENXIO: i32 = 6;
/// `EBUSY`: another program streams from the device.
const EBUSY: i32 = 16;
/// `EIO`: the device failed (e.g. a USB camera's transfer errors).
const EIO: i32 = 5;

/// What the V4L2 backend needs: the device and the source options
/// ([`CameraOptions`]: size, format, tile, levels, buffers, timeout, control delay and units).
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Config {
    /// The capture device, e.g. `/dev/video0`.
    pub device: PathBuf,
    /// Everything else.
    pub options: CameraOptions,
}

impl V4l2Config {
    /// Parses the text after `v4l2:`: `/dev/videoN[?key=value&...]`.
    pub fn parse(text: &str) -> Result<V4l2Config, SourceError> {
        let (device, options) = CameraOptions::parse("v4l2", text)?;
        Ok(V4l2Config {
            device: device.into(),
            options,
        })
    }
}

/// A streaming V4L2 capture device.
pub struct V4l2Camera {
    device: Device,
    stream: Stream<'static>,
    path: PathBuf,
    asm: FrameAssembler,
    controls: ExposureControls,
    delay: ControlDelay,
    /// What the device has now (after rounding to its control grid).
    current: BracketEntry,
    /// The value last written to each control, to write only changes.
    written: (Option<i64>, Option<i64>),
}

impl std::fmt::Debug for V4l2Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("V4l2Camera")
            .field("path", &self.path)
            .field("geometry", self.asm.geometry())
            .field("stats", &self.asm.stats())
            .finish()
    }
}

/// The kind of an I/O error: a timeout, or a device that is gone, busy or failing (the stream
/// cannot go on: `DeviceLost`), else `Other` (a request the driver refuses).
fn io_error(path: &Path, what: &str, e: io::Error) -> SourceError {
    let kind = match (e.kind(), e.raw_os_error()) {
        (io::ErrorKind::TimedOut, _) => ErrorKind::Timeout,
        (_, Some(ENODEV | ENXIO | EBUSY | EIO)) => ErrorKind::DeviceLost,
        _ => ErrorKind::Other,
    };
    SourceError::new(kind, format!("{}: {what}: {e}", path.display()))
}

impl V4l2Camera {
    /// Opens the device, picks and sets a raw mono format, switches auto exposure and gain off
    /// and maps the buffers. Streaming starts with the first frame.
    pub fn open(config: &V4l2Config) -> Result<V4l2Camera, SourceError> {
        let path = config.device.as_path();
        let opt = &config.options;
        if !path.exists() {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!(
                    "V4L2 device {} does not exist (list the devices with `ls /dev/video*` or \
                     `v4l2-ctl --list-devices`)",
                    path.display()
                ),
            ));
        }
        let device = Device::with_path(path).map_err(|e| io_error(path, "cannot open", e))?;
        let caps = device
            .query_caps()
            .map_err(|e| io_error(path, "not a V4L2 device (VIDIOC_QUERYCAP failed)", e))?;
        check_capture_caps(
            caps.capabilities.bits(),
            &format!("{} ({} / {})", path.display(), caps.driver, caps.card),
        )?;
        let offered: Vec<FourCc> = device
            .enum_formats()
            .map_err(|e| io_error(path, "listing formats", e))?
            .iter()
            .map(|d| FourCc(d.fourcc.repr))
            .collect();
        let layout = opt
            .choose(&offered)
            .map_err(|e| SourceError::new(e_kind(&e), format!("{}: {e}", path.display())))?;
        let mut fmt = device
            .format()
            .map_err(|e| io_error(path, "reading the format", e))?;
        fmt.fourcc = v4l::FourCC::new(&layout.fourcc.0);
        if let Some((w, h)) = opt.size {
            fmt.width = w;
            fmt.height = h;
        }
        // Let the driver compute stride and size for the new format.
        fmt.stride = 0;
        fmt.size = 0;
        let got = device
            .set_format(&fmt)
            .map_err(|e| io_error(path, "setting the format", e))?;
        if got.fourcc.repr != layout.fourcc.0 {
            return Err(SourceError::new(
                ErrorKind::Unsupported,
                format!(
                    "{}: asked for {}, the driver set {}",
                    path.display(),
                    layout.fourcc,
                    FourCc(got.fourcc.repr)
                ),
            ));
        }
        if let Some((w, h)) = opt.size {
            if (got.width, got.height) != (w, h) {
                return Err(SourceError::new(
                    ErrorKind::Unsupported,
                    format!(
                        "{}: asked for {w}x{h}, the driver offers {}x{} in {}",
                        path.display(),
                        got.width,
                        got.height,
                        layout.fourcc
                    ),
                ));
            }
        }
        let geometry = FrameGeometry::new(
            layout,
            got.width as usize,
            got.height as usize,
            got.stride as usize,
        )?;
        let format = frame_format(opt, &layout, &geometry, path)?;
        let descs = integer_controls(&device);
        let controls = pick_controls(&descs, opt.exposure_unit_s, opt.gain_unit);
        // Manual exposure and gain, or the driver would fight the bracket.
        if descs.iter().any(|d| d.id == cid::EXPOSURE_AUTO) {
            set_ctrl(&device, cid::EXPOSURE_AUTO, cid::EXPOSURE_MANUAL)
                .map_err(|e| io_error(path, "switching auto exposure off", e))?;
        }
        if descs.iter().any(|d| d.id == cid::AUTOGAIN) {
            set_ctrl(&device, cid::AUTOGAIN, 0)
                .map_err(|e| io_error(path, "switching auto gain off", e))?;
        }
        let current = BracketEntry {
            exposure_s: read_quantity(&device, controls.exposure).unwrap_or(f64::NAN),
            gain: read_quantity(&device, controls.gain).unwrap_or(1.0),
        };
        let schedule = BracketSchedule::single(
            if current.exposure_s.is_finite() && current.exposure_s > 0.0 {
                current.exposure_s
            } else {
                // No readable exposure control: the exposure is unknown, and frames carry a
                // nominal 1 s (set_exposure then fails, saying why).
                1.0
            },
            current.gain,
        )?;
        let current = schedule.entries()[0];
        let delay = ControlDelay::new(
            schedule,
            opt.control_delay.unwrap_or(DEFAULT_CONTROL_DELAY),
            current,
        )?;
        let buffers = opt.buffers.unwrap_or(DEFAULT_BUFFERS);
        let mut stream = Stream::with_buffers(&device, Type::VideoCapture, buffers)
            .map_err(|e| io_error(path, "mapping the capture buffers", e))?;
        stream.set_timeout(opt.timeout.unwrap_or(DEFAULT_TIMEOUT));
        Ok(V4l2Camera {
            device,
            stream,
            path: path.to_path_buf(),
            asm: FrameAssembler::new(geometry, format, path.display().to_string())?,
            controls,
            delay,
            current,
            written: (None, None),
        })
    }

    /// The pixel format and line stride streamed.
    pub fn geometry(&self) -> &FrameGeometry {
        self.asm.geometry()
    }

    /// The shortest and longest exposure the exposure control can set, seconds (`None`
    /// without a usable control).
    pub fn exposure_range(&self) -> Option<(f64, f64)> {
        let (_, r) = self.controls.exposure?;
        Some(((r.min.max(1)) as f64 * r.unit, r.max as f64 * r.unit))
    }

    /// The driver's frame rate (`VIDIOC_G_PARM`), if it reports one.
    pub fn nominal_fps(&self) -> Option<f64> {
        let p = self.device.params().ok()?;
        let (n, d) = (p.interval.numerator, p.interval.denominator);
        (n > 0 && d > 0).then(|| d as f64 / n as f64)
    }

    /// Rounds a schedule to the device's control grid (what the frames will really get).
    fn on_grid(&self, schedule: &BracketSchedule) -> Result<BracketSchedule, SourceError> {
        let Some((_, er)) = self.controls.exposure else {
            return Err(SourceError::new(
                ErrorKind::Unsupported,
                format!(
                    "{}: no exposure control this backend can drive (no \
                     V4L2_CID_EXPOSURE_ABSOLUTE; V4L2_CID_EXPOSURE needs its line time)",
                    self.path.display()
                ),
            ));
        };
        let mut entries = [schedule.entries()[0]; crate::MAX_BRACKET];
        for (out, e) in entries.iter_mut().zip(schedule.entries()) {
            out.exposure_s = er.encode(e.exposure_s)?.1;
            out.gain = match self.controls.gain {
                Some((_, gr)) => gr.encode(e.gain)?.1,
                None if e.gain == 1.0 => 1.0,
                None => {
                    return Err(SourceError::new(
                        ErrorKind::Unsupported,
                        format!("{}: no gain control", self.path.display()),
                    ))
                }
            };
        }
        BracketSchedule::new(&entries[..schedule.len()])
    }

    fn program(&mut self, entry: BracketEntry) -> Result<(), SourceError> {
        if let Some((id, r)) = self.controls.exposure {
            let (v, _) = r.encode(entry.exposure_s)?;
            if self.written.0 != Some(v) {
                set_ctrl(&self.device, id, v)
                    .map_err(|e| io_error(&self.path, "setting the exposure", e))?;
                self.written.0 = Some(v);
            }
        }
        if let Some((id, r)) = self.controls.gain {
            let (v, _) = r.encode(entry.gain)?;
            if self.written.1 != Some(v) {
                set_ctrl(&self.device, id, v)
                    .map_err(|e| io_error(&self.path, "setting the gain", e))?;
                self.written.1 = Some(v);
            }
        }
        self.current = entry;
        Ok(())
    }
}

fn e_kind(e: &SourceError) -> ErrorKind {
    crate::Error::kind(e)
}

/// The frame format: the stream's size and depth with the calibration's levels and tile.
fn frame_format(
    opt: &CameraOptions,
    layout: &PixelLayout,
    g: &FrameGeometry,
    path: &Path,
) -> Result<FrameFormat, SourceError> {
    let format = FrameFormat {
        width: g.width,
        height: g.height,
        bit_depth: layout.bit_depth,
        black_level: opt.black_level,
        white_level: opt.white_for(layout),
        cfa: opt.cfa,
    };
    format.validate().map_err(|e| {
        SourceError::new(
            ErrorKind::Unsupported,
            format!(
                "{}: black={} / white={} do not fit the stream's {} ({}-bit): {e}",
                path.display(),
                format.black_level,
                format.white_level,
                layout.fourcc,
                layout.bit_depth
            ),
        )
    })?;
    Ok(format)
}

/// The device's integer controls (an empty list if it has none or cannot say).
fn integer_controls(device: &Device) -> Vec<ControlDesc> {
    device
        .query_controls()
        .unwrap_or_default()
        .iter()
        .filter(|d| {
            matches!(
                d.typ,
                v4l::control::Type::Integer
                    | v4l::control::Type::Menu
                    | v4l::control::Type::Boolean
            )
        })
        .map(|d| ControlDesc {
            id: d.id,
            min: d.minimum,
            max: d.maximum,
            step: d.step as i64,
            default: d.default,
        })
        .collect()
}

fn read_quantity(device: &Device, c: Option<(u32, super::formats::ControlRange)>) -> Option<f64> {
    let (id, r) = c?;
    match device.control(id).ok()?.value {
        v4l::control::Value::Integer(v) => Some(v as f64 * r.unit),
        _ => None,
    }
}

/// `VIDIOC_S_CTRL` on one integer control, without the allocation `Device::set_control` makes.
fn set_ctrl(device: &Device, id: u32, value: i64) -> io::Result<()> {
    let mut c = v4l::v4l_sys::v4l2_control {
        id,
        value: value.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
    };
    // SAFETY: VIDIOC_S_CTRL reads and writes one v4l2_control, which `c` is.
    unsafe {
        v4l::v4l2::ioctl(
            device.handle().fd(),
            v4l::v4l2::vidioc::VIDIOC_S_CTRL,
            &mut c as *mut _ as *mut std::os::raw::c_void,
        )
    }
}

impl ErrorType for V4l2Camera {
    type Error = SourceError;
}

impl FrameSource for V4l2Camera {
    fn format(&self) -> FrameFormat {
        self.asm.format()
    }

    fn next_frame(&mut self, buf: &mut RawFrameBuf) -> Result<FrameInfo, SourceError> {
        buf.check_fits(&self.asm.format())?;
        if self.controls.exposure.is_some() {
            let next = self.delay.program_next();
            self.program(next)?;
        }
        let (data, meta) = match CaptureStream::next(&mut self.stream) {
            Ok(x) => x,
            Err(e) => return Err(io_error(&self.path, "waiting for a frame", e)),
        };
        let (bytesused, seq32, flags, ts) = (
            meta.bytesused as usize,
            meta.sequence,
            meta.flags,
            meta.timestamp,
        );
        let (entry, pos) = if self.controls.exposure.is_some() {
            self.delay.frame_taken()
        } else {
            (self.current, 0)
        };
        let timestamp_ns = (ts.sec.max(0) as u64) * 1_000_000_000 + (ts.usec.max(0) as u64) * 1000;
        self.asm.accept(
            &DriverBuffer {
                data,
                bytesused,
                sequence: seq32,
                damaged: flags.contains(BufFlags::ERROR),
                timestamp_ns,
                entry,
                bracket: (pos, self.delay.schedule().len() as u8),
            },
            buf,
        )
    }

    fn set_exposure(&mut self, exposure_s: f64) -> Result<(), SourceError> {
        self.set_bracket(&BracketSchedule::single(exposure_s, self.current.gain)?)
    }

    fn set_gain(&mut self, gain: f64) -> Result<(), SourceError> {
        let s = self.delay.schedule();
        let mut e = [s.entries()[0]; crate::MAX_BRACKET];
        for (o, i) in e.iter_mut().zip(s.entries()) {
            *o = BracketEntry { gain, ..*i };
        }
        let s = BracketSchedule::new(&e[..s.len()])?;
        self.set_bracket(&s)
    }

    fn set_bracket(&mut self, schedule: &BracketSchedule) -> Result<(), SourceError> {
        let s = self.on_grid(schedule)?;
        self.delay = ControlDelay::new(s, self.delay.delay(), self.current)?;
        Ok(())
    }

    fn stats(&self) -> StreamStats {
        self.asm.stats()
    }
}

/// The run loop moves sources to its capture thread.
const _: fn() = || {
    fn send<T: Send>() {}
    send::<V4l2Camera>();
};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Error as _;

    #[test]
    fn a_missing_device_is_a_clear_error() {
        let e = V4l2Camera::open(&V4l2Config::parse("/dev/video-none?format=Y12").unwrap())
            .unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Other);
        assert!(
            e.to_string().contains("/dev/video-none does not exist"),
            "{e}"
        );
    }

    #[test]
    fn a_file_that_is_no_v4l2_device_is_refused() {
        // /dev/null opens but answers no VIDIOC_QUERYCAP.
        let e = V4l2Camera::open(&V4l2Config::parse("/dev/null").unwrap()).unwrap_err();
        assert!(e.to_string().contains("not a V4L2 device"), "{e}");
    }
}
