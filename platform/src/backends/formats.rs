//! The pure parsing shared by the V4L2 and libcamera backends, compiled in every build (no
//! feature, no system library) so its tests run in every CI job on recorded buffers:
//!
//! - [`FourCc`] codes and the [`PixelLayout`] each raw one stands for ([`layout_of`]): sample
//!   packing, bit depth, and whether it is a mono readout the RGBP tile can be laid over or a
//!   Bayer mosaic it cannot use;
//! - [`FrameGeometry`]: width, height and line stride checked once, then [`FrameGeometry::unpack`]
//!   cuts a driver buffer to `bytesused` and unpacks it into the caller's `u16` frame with no
//!   allocation (short or damaged buffers are [`ErrorKind::FrameIncomplete`]);
//! - [`SequenceCounter`]: the drivers' wrapping 32-bit frame counters made 64-bit, so gaps count
//!   as drops in [`StreamStats`](crate::StreamStats);
//! - control values: exposure and gain in the units V4L2 and libcamera controls take
//!   ([`ControlRange`], [`libcamera_exposure_us`], [`libcamera_gain`]);
//! - [`ControlDelay`]: which programmed exposure a V4L2 frame was taken with, for drivers that
//!   apply a control a fixed number of frames after it is set.
//!
//! Extra FourCCs (a vendor's own code for an RGBP readout) are named with
//! [`FourccSpec::parse`] (`CODE=PACKING/BITS`, e.g. `RGBP=le16/12`).

use crate::source::{
    BracketEntry, BracketSchedule, ErrorKind, SourceError, StreamStats, MAX_BRACKET,
};
use std::fmt;

/// A four-character code naming a pixel format (V4L2's `v4l2_fourcc`, little-endian in a `u32`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FourCc(pub [u8; 4]);

impl FourCc {
    /// Parses a code of 1 to 4 printable ASCII characters; shorter codes are padded with spaces
    /// as V4L2 does (`Y16` is `Y16 `).
    pub fn parse(text: &str) -> Result<FourCc, SourceError> {
        let b = text.as_bytes();
        if b.is_empty() || b.len() > 4 || !b.iter().all(|c| c.is_ascii_graphic() || *c == b' ') {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!("pixel format {text:?}: expected a FourCC of 1 to 4 ASCII characters"),
            ));
        }
        let mut code = [b' '; 4];
        code[..b.len()].copy_from_slice(b);
        Ok(FourCc(code))
    }

    /// From the `u32` a driver reports (first character in the low byte).
    pub fn from_u32(v: u32) -> FourCc {
        FourCc(v.to_le_bytes())
    }

    /// The `u32` a driver takes.
    pub fn to_u32(self) -> u32 {
        u32::from_le_bytes(self.0)
    }
}

impl fmt::Display for FourCc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for &c in &self.0 {
            let c = if c.is_ascii_graphic() || c == b' ' {
                c as char
            } else {
                '?'
            };
            write!(f, "{c}")?;
        }
        Ok(())
    }
}

/// How samples are laid out in a line of a raw buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Packing {
    /// One byte per sample.
    U8,
    /// One little-endian `u16` per sample, the value in the low bits (V4L2 `Y10 `, `Y12 `,
    /// `Y16 `; libcamera's unpacked `R10`, `R12`, `R16`).
    Le16,
    /// MIPI CSI-2 packed 10-bit: 4 samples in 5 bytes (four high bytes, then the 2-bit low parts
    /// of samples 0..3 from the least significant bits up).
    Csi2P10,
    /// MIPI CSI-2 packed 12-bit: 2 samples in 3 bytes (two high bytes, then the 4-bit low parts).
    Csi2P12,
    /// MIPI CSI-2 packed 14-bit: 4 samples in 7 bytes (four high bytes, then 3 bytes holding the
    /// 6-bit low parts of samples 0..3, least significant first).
    Csi2P14,
}

impl Packing {
    /// Parses `u8`, `le16`, `csi2p10`, `csi2p12`, `csi2p14`.
    pub fn parse(text: &str) -> Result<Packing, SourceError> {
        match text.trim().to_ascii_lowercase().as_str() {
            "u8" => Ok(Packing::U8),
            "le16" => Ok(Packing::Le16),
            "csi2p10" => Ok(Packing::Csi2P10),
            "csi2p12" => Ok(Packing::Csi2P12),
            "csi2p14" => Ok(Packing::Csi2P14),
            _ => Err(SourceError::new(
                ErrorKind::Other,
                format!("packing {text:?}: expected u8, le16, csi2p10, csi2p12 or csi2p14"),
            )),
        }
    }

    /// Samples per packed group and bytes per group.
    fn group(self) -> (usize, usize) {
        match self {
            Packing::U8 => (1, 1),
            Packing::Le16 => (1, 2),
            Packing::Csi2P10 => (4, 5),
            Packing::Csi2P12 => (2, 3),
            Packing::Csi2P14 => (4, 7),
        }
    }

    /// Bytes holding `width` samples (the shortest line stride).
    pub fn row_bytes(self, width: usize) -> usize {
        let (n, b) = self.group();
        width.div_ceil(n) * b
    }

    /// The bit depth a packed group fixes (None for `U8`/`Le16`, whose depth is the format's).
    fn packed_depth(self) -> Option<u8> {
        match self {
            Packing::Csi2P10 => Some(10),
            Packing::Csi2P12 => Some(12),
            Packing::Csi2P14 => Some(14),
            Packing::U8 | Packing::Le16 => None,
        }
    }
}

/// What the photosites of a format are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mosaic {
    /// A plain mono readout: the sensor's own RGBP tile (from the calibration) is laid over it.
    Mono,
    /// A Bayer mosaic (the order named, e.g. `RGGB`): no panchromatic sites, so the RGBP
    /// pipeline cannot use it.
    Bayer(&'static str),
}

/// What a raw pixel format is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct PixelLayout {
    /// The code.
    pub fourcc: FourCc,
    /// The sample packing.
    pub packing: Packing,
    /// Significant bits per sample.
    pub bit_depth: u8,
    /// Mono or Bayer.
    pub mosaic: Mosaic,
}

impl PixelLayout {
    /// Fails with a clear message unless the RGBP tile can be laid over this format.
    pub fn require_mono(&self) -> Result<(), SourceError> {
        match self.mosaic {
            Mosaic::Mono => Ok(()),
            Mosaic::Bayer(order) => Err(SourceError::new(
                ErrorKind::Unsupported,
                format!(
                    "pixel format {:?} is a {order} Bayer mosaic; the RGBP pipeline needs a mono \
                     raw readout (e.g. Y16, Y12, Y10, GREY) over which it lays the sensor's RGBP \
                     tile",
                    self.fourcc.to_string()
                ),
            )),
        }
    }
}

/// A FourCC not built in, named by the user with its layout: `CODE=PACKING/BITS`, e.g.
/// `RGBP=le16/12` or `XR10=csi2p10/10`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FourccSpec(pub PixelLayout);

impl FourccSpec {
    /// Parses `CODE=PACKING/BITS` (a mono readout).
    pub fn parse(text: &str) -> Result<FourccSpec, SourceError> {
        let bad = |why: &str| {
            SourceError::new(
                ErrorKind::Other,
                format!(
                    "pixel format {text:?}: {why}; expected CODE=PACKING/BITS, e.g. RGBP=le16/12"
                ),
            )
        };
        let (code, rest) = text.split_once('=').ok_or_else(|| bad("no '='"))?;
        let (packing, bits) = rest.split_once('/').ok_or_else(|| bad("no '/'"))?;
        let fourcc = FourCc::parse(code.trim())?;
        let packing = Packing::parse(packing)?;
        let bit_depth: u8 = bits
            .trim()
            .parse()
            .ok()
            .filter(|b| (1..=16).contains(b))
            .ok_or_else(|| bad("bits must be 1 to 16"))?;
        let fits = match packing {
            Packing::U8 => bit_depth <= 8,
            Packing::Le16 => true,
            p => p.packed_depth() == Some(bit_depth),
        };
        if !fits {
            return Err(bad("that many bits do not fit the packing"));
        }
        Ok(FourccSpec(PixelLayout {
            fourcc,
            packing,
            bit_depth,
            mosaic: Mosaic::Mono,
        }))
    }
}

/// The raw formats built in: V4L2 mono and Bayer codes, and the CSI-2 packed variants. Bayer
/// codes are listed so that a camera offering only them fails with a clear message.
const BUILT_IN: &[(&[u8; 4], Packing, u8, Mosaic)] = {
    use Mosaic::{Bayer, Mono};
    use Packing::*;
    &[
        (b"GREY", U8, 8, Mono),
        (b"Y10 ", Le16, 10, Mono),
        (b"Y12 ", Le16, 12, Mono),
        (b"Y14 ", Le16, 14, Mono),
        (b"Y16 ", Le16, 16, Mono),
        (b"Y10P", Csi2P10, 10, Mono),
        (b"Y12P", Csi2P12, 12, Mono),
        (b"Y14P", Csi2P14, 14, Mono),
        (b"BA81", U8, 8, Bayer("BGGR")),
        (b"GBRG", U8, 8, Bayer("GBRG")),
        (b"GRBG", U8, 8, Bayer("GRBG")),
        (b"RGGB", U8, 8, Bayer("RGGB")),
        (b"BG10", Le16, 10, Bayer("BGGR")),
        (b"GB10", Le16, 10, Bayer("GBRG")),
        (b"BA10", Le16, 10, Bayer("GRBG")),
        (b"RG10", Le16, 10, Bayer("RGGB")),
        (b"BG12", Le16, 12, Bayer("BGGR")),
        (b"GB12", Le16, 12, Bayer("GBRG")),
        (b"BA12", Le16, 12, Bayer("GRBG")),
        (b"RG12", Le16, 12, Bayer("RGGB")),
        (b"BYR2", Le16, 16, Bayer("BGGR")),
        (b"GB16", Le16, 16, Bayer("GBRG")),
        (b"GR16", Le16, 16, Bayer("GRBG")),
        (b"RG16", Le16, 16, Bayer("RGGB")),
        (b"pBAA", Csi2P10, 10, Bayer("BGGR")),
        (b"pGAA", Csi2P10, 10, Bayer("GBRG")),
        (b"pgAA", Csi2P10, 10, Bayer("GRBG")),
        (b"pRAA", Csi2P10, 10, Bayer("RGGB")),
        (b"pBCC", Csi2P12, 12, Bayer("BGGR")),
        (b"pGCC", Csi2P12, 12, Bayer("GBRG")),
        (b"pgCC", Csi2P12, 12, Bayer("GRBG")),
        (b"pRCC", Csi2P12, 12, Bayer("RGGB")),
    ]
};

/// The layout of `fourcc`: the user's `extra` formats first (they may override a built-in
/// code), then the built-in ones; `None` if unknown.
pub fn layout_of(fourcc: FourCc, extra: &[FourccSpec]) -> Option<PixelLayout> {
    if let Some(s) = extra.iter().find(|s| s.0.fourcc == fourcc) {
        return Some(s.0);
    }
    BUILT_IN
        .iter()
        .find(|(code, ..)| **code == fourcc.0)
        .map(|&(_, packing, bit_depth, mosaic)| PixelLayout {
            fourcc,
            packing,
            bit_depth,
            mosaic,
        })
}

/// Picks the format to stream from those a device offers: a mono one, the user's `extra` codes
/// first, deeper before shallower (16, 14, 12, 10 then 8 bits).
/// With none usable the error lists what the device offers.
pub fn choose_format(offered: &[FourCc], extra: &[FourccSpec]) -> Result<PixelLayout, SourceError> {
    let mut best: Option<(usize, PixelLayout)> = None;
    for &f in offered {
        let Some(l) = layout_of(f, extra) else {
            continue;
        };
        if l.mosaic != Mosaic::Mono {
            continue;
        }
        // Rank: user codes first, then by depth, deeper first.
        let user = extra.iter().any(|s| s.0.fourcc == f);
        let rank = (!user as usize) * 100 + (16 - l.bit_depth as usize);
        if best.is_none_or(|(r, _)| rank < r) {
            best = Some((rank, l));
        }
    }
    if let Some((_, l)) = best {
        return Ok(l);
    }
    let mut list = String::new();
    for (i, f) in offered.iter().enumerate() {
        if i > 0 {
            list.push_str(", ");
        }
        list.push_str(&format!("{:?}", f.to_string()));
    }
    let bayer = offered
        .iter()
        .filter_map(|&f| layout_of(f, extra))
        .any(|l| matches!(l.mosaic, Mosaic::Bayer(_)));
    Err(SourceError::new(
        ErrorKind::Unsupported,
        format!(
            "the device offers no mono raw format the RGBP pipeline can use (offered: {}){}; \
             name a vendor code with CODE=PACKING/BITS if the camera has one",
            if list.is_empty() { "none" } else { &list },
            if bayer {
                "; Bayer formats have no panchromatic sites"
            } else {
                ""
            }
        ),
    ))
}

/// The DRM format modifier libcamera puts on MIPI CSI-2 packed raw formats
/// (`MIPI_FORMAT_MOD_CSI2_PACKED` = `fourcc_mod_code(MIPI, 1)`, vendor MIPI = 0x0a).
pub const MIPI_FORMAT_MOD_CSI2_PACKED: u64 = (0x0a << 56) | 1;

/// The layout of a libcamera pixel format (a DRM FourCC and modifier): the mono raw formats
/// `R8`, `R10`, `R12`, `R14`, `R16` (unpacked little-endian, or CSI-2 packed with
/// [`MIPI_FORMAT_MOD_CSI2_PACKED`]), the Bayer ones (`RG10`, ... as in V4L2) and the user's
/// `extra` codes; `None` if unknown.
pub fn libcamera_layout(fourcc: u32, modifier: u64, extra: &[FourccSpec]) -> Option<PixelLayout> {
    let code = FourCc::from_u32(fourcc);
    let packed = modifier == MIPI_FORMAT_MOD_CSI2_PACKED;
    if modifier != 0 && !packed {
        return None;
    }
    let mono = |bits: u8| {
        let packing = match (packed, bits) {
            (false, 8) => Packing::U8,
            (false, _) => Packing::Le16,
            (true, 10) => Packing::Csi2P10,
            (true, 12) => Packing::Csi2P12,
            (true, 14) => Packing::Csi2P14,
            (true, _) => return None,
        };
        Some(PixelLayout {
            fourcc: code,
            packing,
            bit_depth: bits,
            mosaic: Mosaic::Mono,
        })
    };
    match &code.0 {
        b"R8  " => mono(8),
        b"R10 " => mono(10),
        b"R12 " => mono(12),
        b"R14 " => mono(14),
        b"R16 " => mono(16),
        _ if extra.iter().any(|s| s.0.fourcc == code) => layout_of(code, extra),
        _ => {
            let l = layout_of(code, &[])?;
            if !packed {
                return Some(l);
            }
            let packing = match l.bit_depth {
                10 => Packing::Csi2P10,
                12 => Packing::Csi2P12,
                14 => Packing::Csi2P14,
                _ => return None,
            };
            Some(PixelLayout { packing, ..l })
        }
    }
}

/// The options of a `v4l2:` or `libcamera:` source after its `?`, joined by `&`:
/// `size=WxH`, `format=CODE` (stream this FourCC) or `format=CODE=PACKING/BITS` (a vendor code
/// of a mono RGBP readout), `cfa=TILE` (default SCF1WGWR), `black=DN` (default 0), `white=DN`
/// (default: the format's largest value), `buffers=N`, `timeout-ms=MS`, and for V4L2
/// `control-delay=N`, `exposure-unit-us=US` (the line time of drivers whose exposure control
/// counts lines), `gain-unit=G` (linear gain per unit of the gain control).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraOptions {
    /// Frame size to ask for.
    pub size: Option<(u32, u32)>,
    /// The FourCC to stream, if forced.
    pub format: Option<FourCc>,
    /// Vendor codes with their layouts.
    pub extra_formats: Vec<FourccSpec>,
    /// The sensor's tile.
    pub cfa: mesopic_pipeline::CfaTile,
    /// DN of no light.
    pub black_level: u16,
    /// Saturation DN, if not the format's largest value.
    pub white_level: Option<u16>,
    /// Driver buffers / requests in flight.
    pub buffers: Option<u32>,
    /// Longest wait for a frame.
    pub timeout: Option<std::time::Duration>,
    /// V4L2: frames from setting a control to a frame taken with it.
    pub control_delay: Option<usize>,
    /// V4L2: seconds per unit of `V4L2_CID_EXPOSURE`.
    pub exposure_unit_s: Option<f64>,
    /// V4L2: linear gain per unit of the gain control.
    pub gain_unit: Option<f64>,
}

impl Default for CameraOptions {
    fn default() -> Self {
        CameraOptions {
            size: None,
            format: None,
            extra_formats: Vec::new(),
            cfa: mesopic_pipeline::CfaTile::default_sparse(),
            black_level: 0,
            white_level: None,
            buffers: None,
            timeout: None,
            control_delay: None,
            exposure_unit_s: None,
            gain_unit: None,
        }
    }
}

/// Most buffers a stream may ask for: drivers cap at 32 (VIDEO_MAX_FRAME).
const MAX_BUFFERS: u32 = 32;

impl CameraOptions {
    /// Splits `TARGET?key=value&...` (the text after `v4l2:` or `libcamera:`; `scheme` names it
    /// in errors) into the target and its options.
    pub fn parse(scheme: &str, text: &str) -> Result<(String, CameraOptions), SourceError> {
        let (target, query) = match text.split_once('?') {
            Some((t, q)) => (t.trim(), Some(q)),
            None => (text.trim(), None),
        };
        let bad = |m: String| SourceError::new(ErrorKind::Other, format!("{scheme}:{text}: {m}"));
        if target.is_empty() {
            return Err(bad(format!(
                "no {}",
                if scheme == "v4l2" {
                    "device path, e.g. v4l2:/dev/video0"
                } else {
                    "camera id or index, e.g. libcamera:0"
                }
            )));
        }
        let mut o = CameraOptions::default();
        for kv in query
            .unwrap_or("")
            .split('&')
            .filter(|s| !s.trim().is_empty())
        {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| bad(format!("option {kv:?}: expected KEY=VALUE")))?;
            let (k, v) = (k.trim(), v.trim());
            let num = |what: &str| -> Result<f64, SourceError> {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite() && *x > 0.0)
                    .ok_or_else(|| bad(format!("{k}={v}: expected a positive {what}")))
            };
            let whole = |max: u64| -> Result<u64, SourceError> {
                v.parse::<u64>()
                    .ok()
                    .filter(|x| *x <= max)
                    .ok_or_else(|| bad(format!("{k}={v}: expected a whole number from 0 to {max}")))
            };
            match k {
                "size" => {
                    let (w, h) = v
                        .split_once('x')
                        .and_then(|(w, h)| Some((w.trim().parse().ok()?, h.trim().parse().ok()?)))
                        .filter(|&(w, h): &(u32, u32)| w > 0 && h > 0)
                        .ok_or_else(|| bad(format!("size={v}: expected WxH, e.g. 1280x720")))?;
                    o.size = Some((w, h));
                }
                "format" => match v.split_once('=') {
                    Some(_) => {
                        let spec = FourccSpec::parse(v).map_err(|e| bad(e.to_string()))?;
                        o.format = Some(spec.0.fourcc);
                        o.extra_formats.push(spec);
                    }
                    None => o.format = Some(FourCc::parse(v).map_err(|e| bad(e.to_string()))?),
                },
                "cfa" => {
                    o.cfa = mesopic_pipeline::CfaTile::parse(v).map_err(|e| bad(e.to_string()))?
                }
                "black" => o.black_level = whole(u16::MAX as u64)? as u16,
                "white" => o.white_level = Some(whole(u16::MAX as u64)? as u16),
                "buffers" => {
                    let n = whole(MAX_BUFFERS as u64)? as u32;
                    if n < 2 {
                        return Err(bad(format!("buffers={v}: expected 2 to {MAX_BUFFERS}")));
                    }
                    o.buffers = Some(n);
                }
                "timeout-ms" => {
                    o.timeout = Some(std::time::Duration::from_secs_f64(num("time in ms")? / 1e3))
                }
                "control-delay" => {
                    o.control_delay = Some(whole(MAX_CONTROL_DELAY as u64)? as usize)
                }
                "exposure-unit-us" => o.exposure_unit_s = Some(num("time in us")? * 1e-6),
                "gain-unit" => o.gain_unit = Some(num("gain")?),
                _ => {
                    return Err(bad(format!(
                        "unknown option {k:?}; expected size, format, cfa, black, white, buffers, \
                         timeout-ms, control-delay, exposure-unit-us or gain-unit"
                    )))
                }
            }
        }
        Ok((target.to_string(), o))
    }

    /// The saturation DN for a stream of `layout`: the `white=` option, else the format's
    /// largest value.
    pub fn white_for(&self, layout: &PixelLayout) -> u16 {
        self.white_level.unwrap_or(if layout.bit_depth >= 16 {
            u16::MAX
        } else {
            (1u16 << layout.bit_depth) - 1
        })
    }

    /// The format to stream from those offered: the forced one (which must be offered and
    /// mono), else [`choose_format`].
    pub fn choose(&self, offered: &[FourCc]) -> Result<PixelLayout, SourceError> {
        let Some(code) = self.format else {
            return choose_format(offered, &self.extra_formats);
        };
        if !offered.contains(&code) {
            let list: Vec<String> = offered
                .iter()
                .map(|f| format!("{:?}", f.to_string()))
                .collect();
            return Err(SourceError::new(
                ErrorKind::Unsupported,
                format!(
                    "format {:?} is not offered (offered: {})",
                    code.to_string(),
                    if list.is_empty() {
                        "none".to_string()
                    } else {
                        list.join(", ")
                    }
                ),
            ));
        }
        let l = layout_of(code, &self.extra_formats).ok_or_else(|| {
            SourceError::new(
                ErrorKind::Unsupported,
                format!(
                    "format {:?} is not a raw format this backend knows; name its layout, e.g. \
                     format={}=le16/12",
                    code.to_string(),
                    code.to_string().trim()
                ),
            )
        })?;
        l.require_mono()?;
        Ok(l)
    }
}

/// The frame geometry a stream was configured with, checked once at stream start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameGeometry {
    /// The pixel format.
    pub layout: PixelLayout,
    /// Samples per line.
    pub width: usize,
    /// Lines.
    pub height: usize,
    /// Bytes from one line to the next (`bytesperline`; at least the packed line length).
    pub stride: usize,
}

impl FrameGeometry {
    /// Checks the size against the packing; `stride` 0 means lines are packed back to back.
    pub fn new(
        layout: PixelLayout,
        width: usize,
        height: usize,
        stride: usize,
    ) -> Result<FrameGeometry, SourceError> {
        let bad = |m: String| SourceError::new(ErrorKind::Other, m);
        if width == 0 || height == 0 {
            return Err(bad(format!("frame size {width}x{height}: no photosites")));
        }
        let (group, _) = layout.packing.group();
        if !width.is_multiple_of(group) {
            return Err(bad(format!(
                "width {width} is not a multiple of {group}, which {} packing needs",
                layout.fourcc
            )));
        }
        let row = layout.packing.row_bytes(width);
        let stride = if stride == 0 { row } else { stride };
        if stride < row {
            return Err(bad(format!(
                "line stride {stride} bytes is shorter than {width} samples of {} ({row} bytes)",
                layout.fourcc
            )));
        }
        Ok(FrameGeometry {
            layout,
            width,
            height,
            stride,
        })
    }

    /// The fewest bytes a whole frame takes (the last line needs no padding).
    pub fn min_bytes(&self) -> usize {
        self.stride * (self.height - 1) + self.layout.packing.row_bytes(self.width)
    }

    /// Unpacks the first `bytesused` bytes of `buffer` into `out` (`width * height` samples,
    /// row-major), clipping values above the format's bit depth (junk in unused high bits).
    /// A buffer shorter than a frame is [`ErrorKind::FrameIncomplete`]. Allocates nothing.
    pub fn unpack(
        &self,
        buffer: &[u8],
        bytesused: usize,
        out: &mut [u16],
    ) -> Result<(), SourceError> {
        if out.len() != self.width * self.height {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!(
                    "frame buffer holds {} samples, a {}x{} frame needs {}",
                    out.len(),
                    self.width,
                    self.height,
                    self.width * self.height
                ),
            ));
        }
        let data = &buffer[..bytesused.min(buffer.len())];
        if data.len() < self.min_bytes() {
            return Err(SourceError::new(
                ErrorKind::FrameIncomplete,
                format!(
                    "short frame: {} of the {} bytes a {}x{} {} frame needs",
                    data.len(),
                    self.min_bytes(),
                    self.width,
                    self.height,
                    self.layout.fourcc
                ),
            ));
        }
        let row_bytes = self.layout.packing.row_bytes(self.width);
        let max = if self.layout.bit_depth >= 16 {
            u16::MAX
        } else {
            (1u16 << self.layout.bit_depth) - 1
        };
        for (y, dst) in out.chunks_exact_mut(self.width).enumerate() {
            let src = &data[y * self.stride..y * self.stride + row_bytes];
            unpack_line(self.layout.packing, src, dst, max);
        }
        Ok(())
    }
}

/// Unpacks one line; `src` is exactly the packed line, `dst` its samples.
fn unpack_line(packing: Packing, src: &[u8], dst: &mut [u16], max: u16) {
    match packing {
        Packing::U8 => {
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = (s as u16).min(max);
            }
        }
        Packing::Le16 => {
            for (d, s) in dst.iter_mut().zip(src.chunks_exact(2)) {
                *d = u16::from_le_bytes([s[0], s[1]]).min(max);
            }
        }
        Packing::Csi2P10 => {
            for (d, s) in dst.chunks_exact_mut(4).zip(src.chunks_exact(5)) {
                let lo = s[4] as u16;
                for i in 0..4 {
                    d[i] = ((s[i] as u16) << 2) | ((lo >> (2 * i)) & 0x3);
                }
            }
        }
        Packing::Csi2P12 => {
            for (d, s) in dst.chunks_exact_mut(2).zip(src.chunks_exact(3)) {
                let lo = s[2] as u16;
                d[0] = ((s[0] as u16) << 4) | (lo & 0xF);
                d[1] = ((s[1] as u16) << 4) | (lo >> 4);
            }
        }
        Packing::Csi2P14 => {
            for (d, s) in dst.chunks_exact_mut(4).zip(src.chunks_exact(7)) {
                let lo = u32::from_le_bytes([s[4], s[5], s[6], 0]);
                for i in 0..4 {
                    d[i] = ((s[i] as u16) << 6) | ((lo >> (6 * i)) & 0x3F) as u16;
                }
            }
        }
    }
}

/// V4L2 capability bits (`struct v4l2_capability.device_caps`, linux/videodev2.h).
pub mod cap {
    /// `V4L2_CAP_VIDEO_CAPTURE`: single-planar capture.
    pub const VIDEO_CAPTURE: u32 = 0x0000_0001;
    /// `V4L2_CAP_VIDEO_CAPTURE_MPLANE`: multi-planar capture.
    pub const VIDEO_CAPTURE_MPLANE: u32 = 0x0000_1000;
    /// `V4L2_CAP_STREAMING`: streaming I/O (mmap, userptr, dmabuf).
    pub const STREAMING: u32 = 0x0400_0000;
}

/// Checks a device's capabilities for what the V4L2 backend needs: single-planar capture
/// with streaming I/O. `name` names the device in the message; a multi-planar-only device is
/// told apart (the `v4l` crate cannot stream it).
pub fn check_capture_caps(device_caps: u32, name: &str) -> Result<(), SourceError> {
    let has = |bit: u32| device_caps & bit != 0;
    let why = if !has(cap::VIDEO_CAPTURE) && has(cap::VIDEO_CAPTURE_MPLANE) {
        "offers only the multi-planar capture API, and the v4l2 backend (crate `v4l`) is \
         single-planar; use the libcamera backend (--source libcamera:ID) for this camera"
    } else if !has(cap::VIDEO_CAPTURE) {
        "is not a video capture device"
    } else if !has(cap::STREAMING) {
        "cannot stream (no V4L2_CAP_STREAMING)"
    } else {
        return Ok(());
    };
    Err(SourceError::new(
        ErrorKind::Unsupported,
        format!("{name} {why} (device caps 0x{device_caps:08x})"),
    ))
}

/// One dequeued driver buffer, as a backend sees it.
#[derive(Debug, Clone, Copy)]
pub struct DriverBuffer<'a> {
    /// The mapped buffer (longer than the frame if the driver pads).
    pub data: &'a [u8],
    /// Bytes the driver filled.
    pub bytesused: usize,
    /// The driver's 32-bit frame counter.
    pub sequence: u32,
    /// The driver flagged the buffer as damaged (`V4L2_BUF_FLAG_ERROR`, a libcamera metadata
    /// error or a cancelled request).
    pub damaged: bool,
    /// Capture timestamp, ns.
    pub timestamp_ns: u64,
    /// The exposure and gain the frame was taken with.
    pub entry: BracketEntry,
    /// Its position in the bracket, and the bracket's length.
    pub bracket: (u8, u8),
}

/// The per-frame bookkeeping the V4L2 and libcamera backends share: unpacks each driver
/// buffer into the caller's frame, unwraps the sequence counter, and counts delivered,
/// dropped (sequence gaps) and incomplete frames. Allocates nothing (the error path excepted).
#[derive(Debug, Clone)]
pub struct FrameAssembler {
    geometry: FrameGeometry,
    format: crate::FrameFormat,
    sequence: SequenceCounter,
    stats: StreamStats,
    /// Names the device in errors.
    name: String,
}

impl FrameAssembler {
    /// For frames of `geometry` delivered as `format` (same size); `name` prefixes errors.
    pub fn new(
        geometry: FrameGeometry,
        format: crate::FrameFormat,
        name: impl Into<String>,
    ) -> Result<FrameAssembler, SourceError> {
        if (geometry.width, geometry.height) != (format.width, format.height) {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!(
                    "stream is {}x{}, the frame format {}x{}",
                    geometry.width, geometry.height, format.width, format.height
                ),
            ));
        }
        Ok(FrameAssembler {
            geometry,
            format,
            sequence: SequenceCounter::default(),
            stats: StreamStats::default(),
            name: name.into(),
        })
    }

    /// The stream geometry.
    pub fn geometry(&self) -> &FrameGeometry {
        &self.geometry
    }

    /// The frames' format.
    pub fn format(&self) -> crate::FrameFormat {
        self.format
    }

    /// Counters since the stream started.
    pub fn stats(&self) -> StreamStats {
        self.stats
    }

    /// Fills `out` from `b` and returns the frame's metadata; a damaged or short buffer is
    /// counted and reported as [`ErrorKind::FrameIncomplete`].
    pub fn accept(
        &mut self,
        b: &DriverBuffer<'_>,
        out: &mut crate::RawFrameBuf,
    ) -> Result<crate::FrameInfo, SourceError> {
        out.check_fits(&self.format)?;
        let sequence = self.sequence.extend(b.sequence);
        if b.damaged {
            count_incomplete(&mut self.stats, sequence);
            return Err(SourceError::new(
                ErrorKind::FrameIncomplete,
                format!(
                    "{}: frame {sequence} damaged (flagged by the driver)",
                    self.name
                ),
            ));
        }
        if let Err(e) = self.geometry.unpack(b.data, b.bytesused, out.data_mut()) {
            let kind = crate::Error::kind(&e);
            if kind == ErrorKind::FrameIncomplete {
                count_incomplete(&mut self.stats, sequence);
            }
            return Err(SourceError::new(
                kind,
                format!("{}: frame {sequence}: {e}", self.name),
            ));
        }
        out.set_frame_fields(self.format, b.bracket.0)?;
        self.stats.count_frame(sequence);
        Ok(crate::FrameInfo {
            meta: mesopic_pipeline::FrameMeta {
                sequence,
                timestamp_ns: b.timestamp_ns,
                exposure_s: b.entry.exposure_s,
                analogue_gain: b.entry.gain,
            },
            bracket_index: b.bracket.0,
            bracket_count: b.bracket.1,
        })
    }
}

/// Makes a driver's wrapping 32-bit frame counter 64-bit. A jump back by more than half the
/// range is a wrap; any other jump back (a driver restarting its count) continues the 64-bit
/// count by one, counting nothing as dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SequenceCounter {
    last: Option<(u32, u64)>,
}

impl SequenceCounter {
    /// The 64-bit sequence number of a frame whose driver counter is `seq`.
    pub fn extend(&mut self, seq: u32) -> u64 {
        let ext = match self.last {
            None => seq as u64,
            Some((prev, prev_ext)) => {
                let forward = seq.wrapping_sub(prev);
                // Half the u32 range: beyond it the counter went backwards, not forwards.
                if forward < 1 << 31 {
                    prev_ext + forward as u64
                } else {
                    prev_ext + 1
                }
            }
        };
        self.last = Some((seq, ext));
        ext
    }
}

/// The range of an integer device control (V4L2 `VIDIOC_QUERYCTRL`), and the size of one unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlRange {
    /// Smallest value.
    pub min: i64,
    /// Largest value.
    pub max: i64,
    /// Values are `min + k * step`.
    pub step: i64,
    /// The physical quantity of one unit (seconds for exposure, linear gain for gain).
    pub unit: f64,
}

impl ControlRange {
    /// The control value nearest `quantity` (seconds or linear gain), on the step grid and
    /// clamped to the range, and the quantity that value stands for (the exact setting the
    /// frames will carry in their metadata).
    pub fn encode(&self, quantity: f64) -> Result<(i64, f64), SourceError> {
        if !(quantity.is_finite() && quantity > 0.0) {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!("control value {quantity}: expected a positive number"),
            ));
        }
        let step = self.step.max(1);
        let raw = (quantity / self.unit).round();
        let k = ((raw - self.min as f64) / step as f64).round();
        let v = (self.min as f64 + k * step as f64).clamp(self.min as f64, self.max as f64) as i64;
        // Clamping may leave the grid at `max`; step down onto it.
        let v = v - (v - self.min) % step;
        Ok((v, v as f64 * self.unit))
    }
}

/// V4L2 `V4L2_CID_EXPOSURE_ABSOLUTE` counts in 100 us units (the V4L2 spec).
pub const V4L2_EXPOSURE_ABSOLUTE_UNIT_S: f64 = 100e-6;

/// libcamera's `ExposureTime` control in microseconds (an `i32`), rounded, at least 1 us.
pub fn libcamera_exposure_us(exposure_s: f64) -> Result<i32, SourceError> {
    // i32::MAX microseconds is about 36 minutes: longer is a mistake.
    if !(exposure_s.is_finite() && exposure_s > 0.0 && exposure_s * 1e6 <= i32::MAX as f64) {
        return Err(SourceError::new(
            ErrorKind::Other,
            format!("exposure {exposure_s} s: expected a positive time up to 2147 s"),
        ));
    }
    Ok(((exposure_s * 1e6).round() as i32).max(1))
}

/// libcamera's `AnalogueGain` control (an `f32`, linear).
pub fn libcamera_gain(gain: f64) -> Result<f32, SourceError> {
    if !(gain.is_finite() && gain > 0.0 && gain <= f32::MAX as f64) {
        return Err(SourceError::new(
            ErrorKind::Other,
            format!("gain {gain}: expected a positive factor"),
        ));
    }
    Ok(gain as f32)
}

/// Most frames between setting a control and a frame taken with it that [`ControlDelay`]
/// follows (sensor drivers need 1-3).
pub const MAX_CONTROL_DELAY: usize = 7;

/// The exposure cycle of a backend whose controls take effect `delay` frames after they are
/// set (V4L2 gives no per-frame exposure metadata). Before frame `n` is dequeued the backend
/// programs the entry for frame `n + delay`; frame `n` then carries the entry programmed `delay`
/// frames earlier. Frames before the first programmed one reached the sensor carry the settings
/// the stream started with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlDelay {
    schedule: BracketSchedule,
    delay: usize,
    /// Entries programmed for the frames in flight, oldest first (a ring of `delay + 1`).
    ring: [(BracketEntry, u8); MAX_CONTROL_DELAY + 1],
    head: usize,
    /// Next position in the schedule to program.
    next: usize,
}

impl ControlDelay {
    /// A cycle through `schedule` with controls taking `delay` frames (0..=[`MAX_CONTROL_DELAY`]);
    /// `current` is what the sensor has now, position 0 of a 1-long cycle.
    pub fn new(
        schedule: BracketSchedule,
        delay: usize,
        current: BracketEntry,
    ) -> Result<ControlDelay, SourceError> {
        if delay > MAX_CONTROL_DELAY {
            return Err(SourceError::new(
                ErrorKind::Other,
                format!("control delay {delay} frames; expected 0 to {MAX_CONTROL_DELAY}"),
            ));
        }
        Ok(ControlDelay {
            schedule,
            delay,
            ring: [(current, 0); MAX_CONTROL_DELAY + 1],
            head: 0,
            next: 0,
        })
    }

    /// Frames from programming a setting to a frame taken with it.
    pub fn delay(&self) -> usize {
        self.delay
    }

    /// The schedule.
    pub fn schedule(&self) -> &BracketSchedule {
        &self.schedule
    }

    /// Call once per frame, before dequeuing it: returns the entry to program now (for the frame
    /// `delay` frames ahead).
    pub fn program_next(&mut self) -> BracketEntry {
        let pos = self.next;
        let entry = self.schedule.entries()[pos];
        self.next = (pos + 1) % self.schedule.len();
        let slot = (self.head + self.delay) % (self.delay + 1);
        self.ring[slot] = (entry, pos as u8);
        entry
    }

    /// Call once per frame after dequeuing it: the entry it was taken with and its bracket
    /// position.
    pub fn frame_taken(&mut self) -> (BracketEntry, u8) {
        let r = self.ring[self.head];
        self.head = (self.head + 1) % (self.delay + 1);
        r
    }
}

/// Counts a frame that arrived damaged: the sequence gap before it still counts as drops, the
/// frame itself as incomplete (not delivered).
pub fn count_incomplete(stats: &mut StreamStats, sequence: u64) {
    if let Some(last) = stats.last_sequence {
        if sequence > last + 1 {
            stats.dropped += sequence - last - 1;
        }
    }
    stats.last_sequence = Some(sequence);
    stats.incomplete += 1;
}

/// V4L2 control ids (linux/v4l2-controls.h): the user class starts at 0x00980900, the camera
/// class at 0x009a0900, the image-source class at 0x009e0900.
pub mod cid {
    /// `V4L2_CID_EXPOSURE`: driver-specific units (often lines).
    pub const EXPOSURE: u32 = 0x0098_0911;
    /// `V4L2_CID_AUTOGAIN`: boolean.
    pub const AUTOGAIN: u32 = 0x0098_0912;
    /// `V4L2_CID_GAIN`: driver-specific units.
    pub const GAIN: u32 = 0x0098_0913;
    /// `V4L2_CID_EXPOSURE_AUTO`: menu; 1 is `V4L2_EXPOSURE_MANUAL`.
    pub const EXPOSURE_AUTO: u32 = 0x009a_0901;
    /// `V4L2_CID_EXPOSURE_ABSOLUTE`: 100 us units.
    pub const EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
    /// `V4L2_CID_ANALOGUE_GAIN`: driver-specific units (sensor drivers).
    pub const ANALOGUE_GAIN: u32 = 0x009e_0903;
    /// `V4L2_EXPOSURE_MANUAL`, the manual entry of the `EXPOSURE_AUTO` menu.
    pub const EXPOSURE_MANUAL: i64 = 1;
}

/// An integer control a V4L2 device reports (`VIDIOC_QUERY_EXT_CTRL`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ControlDesc {
    /// Control id.
    pub id: u32,
    /// Smallest value.
    pub min: i64,
    /// Largest value.
    pub max: i64,
    /// Step.
    pub step: i64,
    /// Default value.
    pub default: i64,
}

/// The exposure and gain controls a backend drives, with their units.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ExposureControls {
    /// The exposure control and its range in seconds.
    pub exposure: Option<(u32, ControlRange)>,
    /// The gain control and its range in linear gain.
    pub gain: Option<(u32, ControlRange)>,
}

/// Picks the exposure and gain controls from those a device has:
/// - exposure: `EXPOSURE_ABSOLUTE` (100 us units), else `EXPOSURE` if `exposure_unit_s` says
///   what one of its units is (sensor drivers count lines: the line time);
/// - gain: `ANALOGUE_GAIN`, else `GAIN`; one unit is `gain_unit` (linear), or, unset, the
///   control's default value is taken as unity gain (what most drivers do).
pub fn pick_controls(
    descs: &[ControlDesc],
    exposure_unit_s: Option<f64>,
    gain_unit: Option<f64>,
) -> ExposureControls {
    let find = |id: u32| descs.iter().find(|d| d.id == id);
    let range = |d: &ControlDesc, unit: f64| ControlRange {
        min: d.min,
        max: d.max,
        step: d.step.max(1),
        unit,
    };
    let exposure = match (
        find(cid::EXPOSURE_ABSOLUTE),
        find(cid::EXPOSURE),
        exposure_unit_s,
    ) {
        (Some(d), _, _) => Some((d.id, range(d, V4L2_EXPOSURE_ABSOLUTE_UNIT_S))),
        (None, Some(d), Some(u)) if u > 0.0 => Some((d.id, range(d, u))),
        _ => None,
    };
    let gain = find(cid::ANALOGUE_GAIN)
        .or_else(|| find(cid::GAIN))
        .and_then(|d| {
            let unit = match gain_unit {
                Some(u) if u > 0.0 => u,
                _ if d.default > 0 => 1.0 / d.default as f64,
                _ => return None,
            };
            Some((d.id, range(d, unit)))
        });
    ExposureControls { exposure, gain }
}

/// Bracket positions fit a `u8`.
const _: () = assert!(MAX_BRACKET <= u8::MAX as usize);

#[cfg(test)]
mod tests {
    use super::*;

    fn mono(code: &str) -> PixelLayout {
        layout_of(FourCc::parse(code).unwrap(), &[]).unwrap()
    }

    #[test]
    fn fourcc_round_trips_and_pads() {
        let y16 = FourCc::parse("Y16").unwrap();
        assert_eq!(y16.0, *b"Y16 ");
        // v4l2_fourcc('Y','1','6',' ') = 0x20363159.
        assert_eq!(y16.to_u32(), 0x2036_3159);
        assert_eq!(FourCc::from_u32(0x2036_3159), y16);
        assert_eq!(y16.to_string(), "Y16 ");
        assert!(FourCc::parse("").is_err());
        assert!(FourCc::parse("TOOLONG").is_err());
        assert!(FourCc::parse("a\u{1}").is_err());
    }

    #[test]
    fn built_in_formats_give_depth_and_mosaic() {
        assert_eq!(mono("Y16 ").bit_depth, 16);
        assert_eq!(mono("Y12").packing, Packing::Le16);
        assert_eq!(mono("Y10P").packing, Packing::Csi2P10);
        assert_eq!(mono("GREY").bit_depth, 8);
        let rg10 = mono("RG10");
        assert_eq!(rg10.mosaic, Mosaic::Bayer("RGGB"));
        let e = rg10.require_mono().unwrap_err();
        assert_eq!(crate::Error::kind(&e), ErrorKind::Unsupported);
        assert!(e.to_string().contains("Bayer"), "{e}");
        assert!(layout_of(FourCc::parse("MJPG").unwrap(), &[]).is_none());
    }

    #[test]
    fn user_fourccs_parse_and_override() {
        let s = FourccSpec::parse("RGBP=le16/12").unwrap();
        assert_eq!(s.0.bit_depth, 12);
        assert_eq!(s.0.packing, Packing::Le16);
        assert_eq!(
            layout_of(FourCc::parse("RGBP").unwrap(), &[s]).unwrap(),
            s.0
        );
        // A user may declare a Bayer code as the sensor's mono RGBP readout.
        let o = FourccSpec::parse("RG12=le16/12").unwrap();
        assert_eq!(
            layout_of(FourCc::parse("RG12").unwrap(), &[o])
                .unwrap()
                .mosaic,
            Mosaic::Mono
        );
        for bad in [
            "RGBP",
            "RGBP=le16",
            "RGBP=le17/12",
            "RGBP=csi2p10/12",
            "RGBP=u8/10",
            "=u8/8",
        ] {
            assert!(FourccSpec::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_deepest_mono_format_is_chosen() {
        let f = |s: &str| FourCc::parse(s).unwrap();
        let got = choose_format(&[f("GREY"), f("RG10"), f("Y12 "), f("Y10 ")], &[]).unwrap();
        assert_eq!(got.fourcc, f("Y12 "));
        let user = FourccSpec::parse("XRGB=u8/8").unwrap();
        let got = choose_format(&[f("Y16 "), f("XRGB")], &[user]).unwrap();
        assert_eq!(got.fourcc, f("XRGB"));
        let e = choose_format(&[f("MJPG"), f("pRAA")], &[]).unwrap_err();
        let m = e.to_string();
        assert!(
            m.contains("\"MJPG\"") && m.contains("pRAA") && m.contains("Bayer"),
            "{m}"
        );
    }

    #[test]
    fn y16_lines_are_cut_at_the_stride_and_bytesused() {
        // A recorded 4x2 Y16 buffer with an 10-byte stride (2 padding bytes of 0xEE) and junk
        // beyond bytesused.
        let buf: [u8; 24] = [
            0x01, 0x00, 0x02, 0x01, 0xFF, 0xFF, 0x00, 0x80, 0xEE, 0xEE, // line 0
            0x10, 0x00, 0x20, 0x00, 0x30, 0x00, 0x40, 0x00, 0xEE, 0xEE, // line 1
            0xAB, 0xCD, 0xAB, 0xCD, // past bytesused
        ];
        let g = FrameGeometry::new(mono("Y16 "), 4, 2, 10).unwrap();
        assert_eq!(g.min_bytes(), 18);
        let mut out = [0u16; 8];
        g.unpack(&buf, 18, &mut out).unwrap();
        assert_eq!(out, [1, 0x0102, 0xFFFF, 0x8000, 0x10, 0x20, 0x30, 0x40]);
        // bytesused one short of the last line: incomplete.
        let e = g.unpack(&buf, 17, &mut out).unwrap_err();
        assert_eq!(crate::Error::kind(&e), ErrorKind::FrameIncomplete);
        assert!(e.to_string().contains("17 of the 18"), "{e}");
    }

    #[test]
    fn y10_and_y12_clip_junk_high_bits() {
        let buf = [0xFF, 0x03, 0x00, 0x04, 0xFF, 0xFF, 0x34, 0x12];
        let mut out = [0u16; 4];
        FrameGeometry::new(mono("Y10 "), 4, 1, 0)
            .unwrap()
            .unpack(&buf, 8, &mut out)
            .unwrap();
        assert_eq!(out, [1023, 1023, 1023, 1023]);
        FrameGeometry::new(mono("Y12 "), 4, 1, 0)
            .unwrap()
            .unpack(&buf, 8, &mut out)
            .unwrap();
        assert_eq!(out, [1023, 1024, 4095, 4095]);
    }

    /// Slow reference packers, written from the MIPI CSI-2 definitions bit by bit.
    fn pack_ref(samples: &[u16], bits: u32) -> Vec<u8> {
        let n = match bits {
            10 | 14 => 4,
            12 => 2,
            _ => unreachable!(),
        };
        let mut out = Vec::new();
        for g in samples.chunks(n) {
            for &s in g {
                out.push((s >> (bits - 8)) as u8);
            }
            let mut low_bits: Vec<bool> = Vec::new();
            for &s in g {
                for b in 0..bits - 8 {
                    low_bits.push((s >> b) & 1 == 1);
                }
            }
            for byte in low_bits.chunks(8) {
                out.push(
                    byte.iter()
                        .enumerate()
                        .fold(0u8, |a, (i, &b)| a | ((b as u8) << i)),
                );
            }
        }
        out
    }

    #[test]
    fn csi2_packings_match_a_bitwise_reference() {
        for (code, bits) in [("Y10P", 10u32), ("Y12P", 12), ("Y14P", 14)] {
            let (w, h) = (8usize, 3usize);
            let samples: Vec<u16> = (0..w * h)
                .map(|i| ((i as u32).wrapping_mul(2_654_435_761) >> (32 - bits)) as u16)
                .collect();
            let line_bytes = Packing::row_bytes(mono(code).packing, w);
            let stride = line_bytes + 3;
            let mut buf = vec![0x5Au8; stride * h];
            for y in 0..h {
                let p = pack_ref(&samples[y * w..(y + 1) * w], bits);
                assert_eq!(p.len(), line_bytes, "{code}");
                buf[y * stride..y * stride + line_bytes].copy_from_slice(&p);
            }
            let g = FrameGeometry::new(mono(code), w, h, stride).unwrap();
            let mut out = vec![0u16; w * h];
            g.unpack(&buf, buf.len(), &mut out).unwrap();
            assert_eq!(out, samples, "{code}");
        }
        // Known answer for CSI-2 RAW10 worked by hand: samples 0x3FF, 0x001, 0x200, 0x155 pack
        // to FF 00 80 55 | low bits 11, 01, 00, 01 -> 0b01_00_01_11 = 0x47.
        let mut out = [0u16; 4];
        FrameGeometry::new(mono("Y10P"), 4, 1, 0)
            .unwrap()
            .unpack(&[0xFF, 0x00, 0x80, 0x55, 0x47], 5, &mut out)
            .unwrap();
        assert_eq!(out, [0x3FF, 0x001, 0x200, 0x155]);
    }

    #[test]
    fn geometry_rejects_strides_and_widths_that_cannot_be() {
        assert!(FrameGeometry::new(mono("Y16 "), 4, 2, 7).is_err());
        let e = FrameGeometry::new(mono("Y10P"), 6, 2, 0).unwrap_err();
        assert!(e.to_string().contains("multiple of 4"), "{e}");
        assert!(FrameGeometry::new(mono("Y16 "), 0, 2, 0).is_err());
        let g = FrameGeometry::new(mono("Y16 "), 4, 2, 0).unwrap();
        let mut small = [0u16; 7];
        assert_eq!(
            crate::Error::kind(&g.unpack(&[0; 16], 16, &mut small).unwrap_err()),
            ErrorKind::Other
        );
    }

    #[test]
    fn recorded_y12_frame_file_unpacks() {
        // platform/tests/data/y12_8x4_stride20.raw: an 8x4 Y12 frame, stride 20 bytes (4 padding
        // bytes a line), sample (x, y) = 256 * y + 17 * x + 1, written by the generator in the
        // data folder's README; 4 trailing junk bytes past bytesused = 80.
        let buf = include_bytes!("../../tests/data/y12_8x4_stride20.raw");
        assert_eq!(buf.len(), 84);
        let g = FrameGeometry::new(mono("Y12 "), 8, 4, 20).unwrap();
        let mut out = [0u16; 32];
        g.unpack(buf, 80, &mut out).unwrap();
        for y in 0..4 {
            for x in 0..8 {
                assert_eq!(out[y * 8 + x], (256 * y + 17 * x + 1) as u16, "({x}, {y})");
            }
        }
    }

    #[test]
    fn a_recorded_stream_is_assembled_and_counted() {
        // Four recorded Y10 buffers of a 4x2 stream (stride 10: 2 padding bytes a line), as a
        // driver hands them over: a good frame (seq 7), one flagged damaged (8), one cut short
        // at bytesused 12 (9), then a good one after a gap (12: 10 and 11 lost).
        let frame = |v: u16| {
            let mut b = [0xEEu8; 20];
            for y in 0..2 {
                for x in 0..4 {
                    let s = (v + (y * 4 + x) as u16).to_le_bytes();
                    b[y * 10 + 2 * x..y * 10 + 2 * x + 2].copy_from_slice(&s);
                }
            }
            b
        };
        let l = mono("Y10 ");
        let g = FrameGeometry::new(l, 4, 2, 10).unwrap();
        let format = crate::FrameFormat {
            width: 4,
            height: 2,
            bit_depth: 10,
            black_level: 16,
            white_level: 1023,
            cfa: mesopic_pipeline::CfaTile::default(),
        };
        let mut asm = FrameAssembler::new(g, format, "/dev/video9").unwrap();
        let mut out = crate::RawFrameBuf::new(format);
        let e = |x: f64| BracketEntry {
            exposure_s: x,
            gain: 2.0,
        };
        let (f1, f2, f3, f4) = (frame(100), frame(200), frame(300), frame(1020));
        let bufs = [
            (&f1, 20, 7, false, e(0.001), (0, 2)),
            (&f2, 20, 8, true, e(0.008), (1, 2)),
            (&f3, 12, 9, false, e(0.001), (0, 2)),
            (&f4, 18, 12, false, e(0.008), (1, 2)),
        ];
        let mut got = Vec::new();
        for (k, (data, used, seq, damaged, entry, bracket)) in bufs.into_iter().enumerate() {
            let b = DriverBuffer {
                data: data.as_slice(),
                bytesused: used,
                sequence: seq,
                damaged,
                timestamp_ns: 1_000 * k as u64,
                entry,
                bracket,
            };
            got.push(asm.accept(&b, &mut out).map(|i| (i, out.data().to_vec())));
        }
        let (i0, d0) = got[0].as_ref().unwrap();
        assert_eq!(d0, &[100, 101, 102, 103, 104, 105, 106, 107]);
        assert_eq!(
            (i0.meta.sequence, i0.meta.exposure_s, i0.meta.analogue_gain),
            (7, 0.001, 2.0)
        );
        for (k, says) in [(1, "damaged"), (2, "short frame")] {
            let err = got[k].as_ref().unwrap_err();
            assert_eq!(crate::Error::kind(err), ErrorKind::FrameIncomplete);
            assert!(
                err.to_string().contains(says) && err.to_string().contains("/dev/video9"),
                "{err}"
            );
        }
        let (i3, d3) = got[3].as_ref().unwrap();
        // 1020..1027 clipped at the 10-bit top.
        assert_eq!(d3, &[1020, 1021, 1022, 1023, 1023, 1023, 1023, 1023]);
        assert_eq!(
            (i3.meta.sequence, i3.bracket_index, i3.bracket_count),
            (12, 1, 2)
        );
        assert_eq!(i3.meta.timestamp_ns, 3_000);
        assert_eq!(out.bracket_index(), 1);
        let s = asm.stats();
        assert_eq!((s.delivered, s.incomplete, s.dropped), (2, 2, 2));
        // A buffer for another size is refused before anything is counted.
        let mut wrong = crate::RawFrameBuf::new(crate::FrameFormat { width: 8, ..format });
        let b = DriverBuffer {
            data: &f1,
            bytesused: 20,
            sequence: 13,
            damaged: false,
            timestamp_ns: 0,
            entry: e(0.001),
            bracket: (0, 1),
        };
        assert!(asm.accept(&b, &mut wrong).is_err());
        assert_eq!(asm.stats().delivered, 2);
    }

    #[test]
    fn multi_planar_only_devices_are_told_apart() {
        // Recorded device_caps: a UVC webcam (capture, extended pix format, streaming) and a
        // SoC capture block offering only the multi-planar API.
        assert!(check_capture_caps(0x0420_0001, "/dev/video0").is_ok());
        let e = check_capture_caps(0x0420_1000, "/dev/video0").unwrap_err();
        assert_eq!(crate::Error::kind(&e), ErrorKind::Unsupported);
        let m = e.to_string();
        assert!(
            m.contains("multi-planar") && m.contains("libcamera") && m.contains("0x04201000"),
            "{m}"
        );
        // A metadata node and a capture node without streaming.
        let m = check_capture_caps(0x0480_0000, "/dev/video1")
            .unwrap_err()
            .to_string();
        assert!(m.contains("not a video capture device"), "{m}");
        let m = check_capture_caps(0x0100_0001, "/dev/video2")
            .unwrap_err()
            .to_string();
        assert!(m.contains("cannot stream"), "{m}");
    }

    #[test]
    fn sequence_gaps_and_wraps_count_as_drops() {
        let mut c = SequenceCounter::default();
        let mut stats = crate::StreamStats::default();
        for seq in [u32::MAX - 2, u32::MAX - 1, 1, 2, 5] {
            stats.count_frame(c.extend(seq));
        }
        // u32::MAX and 0 are lost over the wrap, 3 and 4 later.
        assert_eq!(stats.dropped, 4);
        assert_eq!(stats.last_sequence, Some(u32::MAX as u64 + 6));
        // A driver restarting its count at 0 continues without drops.
        let before = stats.dropped;
        stats.count_frame(c.extend(0));
        assert_eq!(stats.dropped, before);
        assert_eq!(stats.last_sequence, Some(u32::MAX as u64 + 7));
    }

    #[test]
    fn control_values_land_on_the_device_grid() {
        // V4L2 exposure_absolute: 100 us units, 1..=5000, step 1.
        let r = ControlRange {
            min: 1,
            max: 5000,
            step: 1,
            unit: V4L2_EXPOSURE_ABSOLUTE_UNIT_S,
        };
        assert_eq!(r.encode(0.00833).unwrap().0, 83);
        assert!((r.encode(0.00833).unwrap().1 - 0.0083).abs() < 1e-12);
        assert_eq!(r.encode(1e-6).unwrap(), (1, 100e-6));
        assert_eq!(r.encode(10.0).unwrap().0, 5000);
        assert!(r.encode(0.0).is_err() && r.encode(f64::NAN).is_err());
        // A gain in 1/16 steps from 16 (1x) to 248 (15.5x), step 8 (0.5x).
        let g = ControlRange {
            min: 16,
            max: 250,
            step: 8,
            unit: 1.0 / 16.0,
        };
        assert_eq!(g.encode(2.0).unwrap(), (32, 2.0));
        assert_eq!(g.encode(2.2).unwrap(), (32, 2.0));
        assert_eq!(g.encode(100.0).unwrap(), (248, 15.5));
        assert_eq!(libcamera_exposure_us(0.0125).unwrap(), 12500);
        assert_eq!(libcamera_exposure_us(1e-9).unwrap(), 1);
        assert!(libcamera_exposure_us(1e4).is_err());
        assert_eq!(libcamera_gain(4.0).unwrap(), 4.0f32);
        assert!(libcamera_gain(-1.0).is_err());
    }

    #[test]
    fn libcamera_formats_map_with_their_modifiers() {
        let f = |s: &str| FourCc::parse(s).unwrap().to_u32();
        let r12 = libcamera_layout(f("R12"), 0, &[]).unwrap();
        assert_eq!(
            (r12.packing, r12.bit_depth, r12.mosaic),
            (Packing::Le16, 12, Mosaic::Mono)
        );
        let r10p = libcamera_layout(f("R10"), MIPI_FORMAT_MOD_CSI2_PACKED, &[]).unwrap();
        assert_eq!(r10p.packing, Packing::Csi2P10);
        assert_eq!(
            libcamera_layout(f("R8"), 0, &[]).unwrap().packing,
            Packing::U8
        );
        assert!(libcamera_layout(f("R16"), MIPI_FORMAT_MOD_CSI2_PACKED, &[]).is_none());
        // SRGGB12_CSI2P: a Bayer mosaic, packed.
        let b = libcamera_layout(f("RG12"), MIPI_FORMAT_MOD_CSI2_PACKED, &[]).unwrap();
        assert_eq!(
            (b.packing, b.mosaic),
            (Packing::Csi2P12, Mosaic::Bayer("RGGB"))
        );
        assert!(b.require_mono().is_err());
        // Unknown modifiers (tiled, compressed) are not raw readouts we can unpack.
        assert!(libcamera_layout(f("R12"), 0x0a00_0000_0000_0002, &[]).is_none());
        assert!(libcamera_layout(f("YUYV"), 0, &[]).is_none());
    }

    #[test]
    fn source_options_parse_or_explain() {
        let (t, o) = CameraOptions::parse("v4l2", "/dev/video2").unwrap();
        assert_eq!(
            (t.as_str(), o.clone()),
            ("/dev/video2", CameraOptions::default())
        );
        let (t, o) = CameraOptions::parse(
            "v4l2",
            "/dev/video0?size=1320x736&format=RGBP=le16/12&cfa=SCF1WRWG&black=64&white=4000\
             &buffers=6&timeout-ms=500&control-delay=1&exposure-unit-us=29.6&gain-unit=0.0625",
        )
        .unwrap();
        assert_eq!(t, "/dev/video0");
        assert_eq!(o.size, Some((1320, 736)));
        assert_eq!(o.format, Some(FourCc::parse("RGBP").unwrap()));
        assert_eq!(o.extra_formats.len(), 1);
        assert_eq!(o.cfa.pfnc_name(), Some("SCF1WRWG"));
        assert_eq!(
            (o.black_level, o.white_level, o.buffers),
            (64, Some(4000), Some(6))
        );
        assert_eq!(o.timeout, Some(std::time::Duration::from_millis(500)));
        assert_eq!(o.control_delay, Some(1));
        assert!((o.exposure_unit_s.unwrap() - 29.6e-6).abs() < 1e-15);
        assert_eq!(o.gain_unit, Some(0.0625));
        let (_, o) = CameraOptions::parse("libcamera", "0?format=Y12").unwrap();
        assert_eq!(o.format, Some(FourCc::parse("Y12 ").unwrap()));
        for (bad, says) in [
            ("", "no device path"),
            ("?size=1x1", "no device path"),
            ("/dev/video0?size=10", "WxH"),
            ("/dev/video0?black=70000", "0 to 65535"),
            ("/dev/video0?buffers=1", "2 to 32"),
            ("/dev/video0?control-delay=9", "0 to 7"),
            ("/dev/video0?fps=3", "unknown option"),
            ("/dev/video0?cfa=RGGB", "no P site"),
            ("/dev/video0?format=TOOLONG", "FourCC"),
            ("/dev/video0?gain-unit=-1", "positive"),
            ("/dev/video0?nokey", "KEY=VALUE"),
        ] {
            let e = CameraOptions::parse("v4l2", bad).unwrap_err().to_string();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn forced_formats_must_be_offered_and_mono() {
        let f = |s: &str| FourCc::parse(s).unwrap();
        let offered = [f("Y16 "), f("Y12 "), f("RG10"), f("XYZW")];
        let (_, o) = CameraOptions::parse("v4l2", "/dev/video0?format=Y12").unwrap();
        let l = o.choose(&offered).unwrap();
        assert_eq!(l.fourcc, f("Y12 "));
        assert_eq!(o.white_for(&l), 4095);
        let (_, o) = CameraOptions::parse("v4l2", "/dev/video0?format=Y10").unwrap();
        assert!(o
            .choose(&offered)
            .unwrap_err()
            .to_string()
            .contains("not offered"));
        let (_, o) = CameraOptions::parse("v4l2", "/dev/video0?format=RG10").unwrap();
        assert!(o
            .choose(&offered)
            .unwrap_err()
            .to_string()
            .contains("Bayer"));
        let (_, o) = CameraOptions::parse("v4l2", "/dev/video0?format=XYZW").unwrap();
        assert!(o
            .choose(&offered)
            .unwrap_err()
            .to_string()
            .contains("format=XYZW=le16/12"));
        let (_, o) =
            CameraOptions::parse("v4l2", "/dev/video0?format=XYZW=u8/8&white=200").unwrap();
        let l = o.choose(&offered).unwrap();
        assert_eq!((l.packing, o.white_for(&l)), (Packing::U8, 200));
        // Unforced: the deepest mono format, white at its top.
        let l = CameraOptions::default().choose(&offered).unwrap();
        assert_eq!(
            (l.fourcc, CameraOptions::default().white_for(&l)),
            (f("Y16 "), 65535)
        );
    }

    #[test]
    fn controls_are_picked_with_their_units() {
        let d = |id, min, max, step, default| ControlDesc {
            id,
            min,
            max,
            step,
            default,
        };
        // A UVC camera: exposure_absolute 1..5000 and gain 0..255 default 32.
        let uvc = [
            d(cid::EXPOSURE_ABSOLUTE, 1, 5000, 1, 156),
            d(cid::GAIN, 0, 255, 1, 32),
        ];
        let c = pick_controls(&uvc, None, None);
        let (id, r) = c.exposure.unwrap();
        assert_eq!((id, r.unit), (cid::EXPOSURE_ABSOLUTE, 100e-6));
        let (id, g) = c.gain.unwrap();
        assert_eq!(id, cid::GAIN);
        assert_eq!(g.encode(2.0).unwrap(), (64, 2.0));
        // A sensor driver: exposure in lines (unknown unit unless told), analogue gain preferred.
        let sensor = [
            d(cid::EXPOSURE, 4, 2000, 1, 1000),
            d(cid::GAIN, 0, 100, 1, 10),
            d(cid::ANALOGUE_GAIN, 16, 256, 1, 16),
        ];
        let c = pick_controls(&sensor, None, None);
        assert!(c.exposure.is_none());
        assert_eq!(c.gain.unwrap().0, cid::ANALOGUE_GAIN);
        // 30 us lines: 10 ms is 333 lines, 9.99 ms exactly.
        let c = pick_controls(&sensor, Some(30e-6), Some(1.0 / 16.0));
        let (v, s) = c.exposure.unwrap().1.encode(0.010).unwrap();
        assert_eq!(v, 333);
        assert!((s - 0.00999).abs() < 1e-12);
        assert_eq!(c.gain.unwrap().1.encode(4.0).unwrap(), (64, 4.0));
        assert_eq!(pick_controls(&[], None, None), ExposureControls::default());
    }

    #[test]
    fn incomplete_frames_count_gaps_but_are_not_delivered() {
        let mut s = crate::StreamStats::default();
        s.count_frame(10);
        count_incomplete(&mut s, 13);
        s.count_frame(14);
        assert_eq!((s.delivered, s.dropped, s.incomplete), (2, 2, 1));
    }

    #[test]
    fn delayed_controls_tag_each_frame_with_its_exposure() {
        let e = |x: f64| BracketEntry {
            exposure_s: x,
            gain: 1.0,
        };
        let s = BracketSchedule::new(&[e(0.001), e(0.008), e(0.064)]).unwrap();
        let mut d = ControlDelay::new(s, 2, e(0.5)).unwrap();
        let mut taken = Vec::new();
        let mut programmed = Vec::new();
        for _ in 0..7 {
            programmed.push(d.program_next().exposure_s);
            taken.push(d.frame_taken());
        }
        assert_eq!(
            programmed,
            [0.001, 0.008, 0.064, 0.001, 0.008, 0.064, 0.001]
        );
        let got: Vec<(f64, u8)> = taken.iter().map(|(e, i)| (e.exposure_s, *i)).collect();
        // Two frames at the starting exposure, then the bracket two frames late.
        assert_eq!(
            got,
            [
                (0.5, 0),
                (0.5, 0),
                (0.001, 0),
                (0.008, 1),
                (0.064, 2),
                (0.001, 0),
                (0.008, 1)
            ]
        );
        // Without delay every frame carries what was just programmed.
        let mut d0 = ControlDelay::new(s, 0, e(0.5)).unwrap();
        d0.program_next();
        assert_eq!(d0.frame_taken().0.exposure_s, 0.001);
        assert!(ControlDelay::new(s, MAX_CONTROL_DELAY + 1, e(0.5)).is_err());
    }
}
