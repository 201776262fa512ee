//! The channels of a mesopic clip and their message encodings (documented for users in
//! `platform/README.md`, "Recording format"):
//!
//! - [`RAW_TOPIC`]: `mesopic_msgs/msg/RawFrame`, schema encoding `ros2msg`, message encoding
//!   `cdr` (little-endian plain CDR, as ROS 2 writes it). The fixed fields come first, so the
//!   samples always start at byte [`RAW_DATA_OFFSET`] of the message.
//! - [`PROCESSED_TOPIC`]: `foxglove.RawImage` (schema encoding `jsonschema`, message encoding
//!   `json`, pixel bytes in base64), 8-bit `rgb8`.
//! - [`TELEMETRY_TOPIC`]: `mesopic.Telemetry` (`jsonschema` + `json`).
//! - [`SCENE_TOPIC`]: `mesopic.SceneTruth` (`jsonschema` + `json`), the virtual camera's ground
//!   truth (scene time, luminance of each light).
//!
//! Encoders write into caller-owned byte vectors whose capacity is reserved once, so a steady
//! recording loop allocates nothing here.

use crate::source::{FrameFormat, FrameInfo};
use mesopic_pipeline::{CfaTile, FrameMeta};
use std::fmt::Write as _;

/// Topic of the raw mosaic frames.
pub const RAW_TOPIC: &str = "/mesopic/raw";
/// Topic of processed 8-bit RGB frames.
pub const PROCESSED_TOPIC: &str = "/mesopic/processed";
/// Topic of per-frame pipeline telemetry.
pub const TELEMETRY_TOPIC: &str = "/mesopic/telemetry";
/// Topic of the virtual camera's ground truth.
pub const SCENE_TOPIC: &str = "/mesopic/scene";

/// Schema name of the raw frames (a ROS 2 message definition).
pub const RAW_SCHEMA_NAME: &str = "mesopic_msgs/msg/RawFrame";

/// The ROS 2 message definition of a raw frame (schema encoding `ros2msg`). Field order is the
/// CDR order; see `platform/README.md` for the byte offsets.
pub const RAW_SCHEMA: &str = "\
# A raw RGBP mosaic frame as read from the sensor (mesopic, platform/README.md).
uint64 sequence        # camera frame counter; gaps are dropped frames
uint64 timestamp_ns    # sensor timestamp of the start of exposure, ns (any fixed origin)
float64 exposure_s     # exposure time, s
float64 analogue_gain  # analogue gain, linear (1 = unity)
uint32 width           # photosites per row
uint32 height          # rows
uint16 black_level     # DN of no light
uint16 white_level     # saturation DN
uint8 bit_depth        # bits per sample, 1..16
uint8 bracket_index    # position of this exposure in the bracket, 0-based
uint8 bracket_count    # length of the bracket cycle (1 = fixed exposure)
uint8 flags            # reserved, 0
uint16[] data          # width*height samples, row-major, stride = width
string cfa             # CFA tile, rows separated by '/', e.g. PGPR/GPRP/PBPG/BPGP
";

/// CDR encapsulation header: plain CDR, little-endian (`0x0001`), no options.
const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Byte offset of the first sample in a raw-frame message: 4 bytes of CDR header, 48 bytes of
/// fixed fields, the 4-byte sample count.
pub const RAW_DATA_OFFSET: usize = 4 + 48 + 4;

/// Longest CFA string a raw message carries: `PGPR/GPRP/PBPG/BPGP` is 19 bytes; anything far
/// longer is a corrupt message.
const MAX_CFA_LEN: usize = 64;

/// Bytes of a raw-frame message for `width * height` samples and a CFA string of `cfa_len`.
pub fn raw_message_len(samples: usize, cfa_len: usize) -> usize {
    let after_data = RAW_DATA_OFFSET + 2 * samples;
    // The string's u32 length is aligned to 4 relative to the end of the CDR header.
    let len_at = 4 + (after_data - 4).div_ceil(4) * 4;
    len_at + 4 + cfa_len + 1
}

/// The largest raw message for frames of `format` (the writer reserves this once).
pub fn raw_message_capacity(format: &FrameFormat) -> usize {
    raw_message_len(format.width * format.height, MAX_CFA_LEN)
}

/// Writes the CFA tile as text (`PGPR/GPRP/...`) into a stack buffer; returns its length.
fn cfa_text(tile: &CfaTile, out: &mut [u8; MAX_CFA_LEN]) -> usize {
    let mut n = 0;
    for y in 0..tile.size() {
        if y > 0 {
            out[n] = b'/';
            n += 1;
        }
        for x in 0..tile.size() {
            out[n] = tile.channel_at(x, y).letter() as u8;
            n += 1;
        }
    }
    n
}

/// Encodes one raw frame (samples packed row-major) into `out` (cleared first).
pub fn encode_raw(format: &FrameFormat, data: &[u16], info: &FrameInfo, out: &mut Vec<u8>) {
    out.clear();
    append_raw(format, data, info, out);
}

/// Appends one raw-frame message to `out` (what the clip writer does, straight into its write
/// buffer): at most [`raw_message_capacity`] bytes.
pub fn append_raw(format: &FrameFormat, data: &[u16], info: &FrameInfo, out: &mut Vec<u8>) {
    let mut cfa = [0u8; MAX_CFA_LEN];
    let cfa_len = cfa_text(&format.cfa, &mut cfa);
    let base = out.len();
    out.extend_from_slice(&CDR_LE_HEADER);
    let m = &info.meta;
    out.extend_from_slice(&m.sequence.to_le_bytes());
    out.extend_from_slice(&m.timestamp_ns.to_le_bytes());
    out.extend_from_slice(&m.exposure_s.to_le_bytes());
    out.extend_from_slice(&m.analogue_gain.to_le_bytes());
    out.extend_from_slice(&(format.width as u32).to_le_bytes());
    out.extend_from_slice(&(format.height as u32).to_le_bytes());
    out.extend_from_slice(&format.black_level.to_le_bytes());
    out.extend_from_slice(&format.white_level.to_le_bytes());
    out.extend_from_slice(&[format.bit_depth, info.bracket_index, info.bracket_count, 0]);
    out.extend_from_slice(&(data.len() as u32).to_le_bytes());
    debug_assert_eq!(out.len() - base, RAW_DATA_OFFSET);
    let start = out.len();
    out.resize(start + 2 * data.len(), 0);
    for (dst, v) in out[start..].chunks_exact_mut(2).zip(data) {
        dst.copy_from_slice(&v.to_le_bytes());
    }
    while !(out.len() - base - 4).is_multiple_of(4) {
        out.push(0);
    }
    out.extend_from_slice(&((cfa_len + 1) as u32).to_le_bytes());
    out.extend_from_slice(&cfa[..cfa_len]);
    out.push(0);
}

/// The fixed fields of a raw-frame message, decoded without touching the samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawHeader {
    /// Frame format (size, bit depth, levels, CFA).
    pub format: FrameFormat,
    /// Metadata and bracket position.
    pub info: FrameInfo,
}

/// Why a raw-frame message could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodeError(pub String);

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}
fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes(b[at..at + 2].try_into().expect("2 bytes"))
}

/// Remembers the last CFA string parsed, so that a stream of frames with the same tile parses
/// it once (parsing allocates; the per-frame path must not).
#[derive(Debug, Clone)]
pub struct CfaCache {
    text: [u8; MAX_CFA_LEN],
    len: usize,
    tile: Option<CfaTile>,
}

impl Default for CfaCache {
    fn default() -> Self {
        CfaCache {
            text: [0; MAX_CFA_LEN],
            len: 0,
            tile: None,
        }
    }
}

impl CfaCache {
    fn parse(&mut self, text: &[u8]) -> Result<CfaTile, DecodeError> {
        if let Some(t) = self.tile {
            if self.text[..self.len] == *text {
                return Ok(t);
            }
        }
        let s = std::str::from_utf8(text)
            .map_err(|_| DecodeError("raw frame message: CFA string is not UTF-8".into()))?;
        let tile = CfaTile::parse(s).map_err(|e| DecodeError(format!("raw frame message: {e}")))?;
        self.text[..text.len()].copy_from_slice(text);
        self.len = text.len();
        self.tile = Some(tile);
        Ok(tile)
    }
}

/// Decodes the fixed fields and the CFA of a raw-frame message and checks its length.
pub fn decode_raw_header(msg: &[u8]) -> Result<RawHeader, DecodeError> {
    decode_raw_header_cached(msg, &mut CfaCache::default())
}

/// [`decode_raw_header`] with a CFA cache kept by the caller (allocation-free after the first
/// frame).
pub fn decode_raw_header_cached(
    msg: &[u8],
    cache: &mut CfaCache,
) -> Result<RawHeader, DecodeError> {
    let bad = |what: String| Err(DecodeError(format!("raw frame message: {what}")));
    if msg.len() < RAW_DATA_OFFSET {
        return bad(format!(
            "{} bytes, shorter than the {RAW_DATA_OFFSET}-byte header",
            msg.len()
        ));
    }
    if msg[..4] != CDR_LE_HEADER {
        return bad(format!(
            "CDR header {:02x?}; expected little-endian plain CDR {CDR_LE_HEADER:02x?}",
            &msg[..4]
        ));
    }
    let b = &msg[4..];
    let meta = FrameMeta {
        sequence: u64_at(b, 0),
        timestamp_ns: u64_at(b, 8),
        exposure_s: f64::from_bits(u64_at(b, 16)),
        analogue_gain: f64::from_bits(u64_at(b, 24)),
    };
    let (width, height) = (u32_at(b, 32) as usize, u32_at(b, 36) as usize);
    let (black_level, white_level) = (u16_at(b, 40), u16_at(b, 42));
    let (bit_depth, bracket_index, bracket_count) = (b[44], b[45], b[46]);
    let samples = u32_at(b, 48) as usize;
    if width.checked_mul(height) != Some(samples) {
        return bad(format!("{samples} samples for a {width}x{height} frame"));
    }
    let after_data = RAW_DATA_OFFSET + 2 * samples;
    let len_at = 4 + (after_data - 4).div_ceil(4) * 4;
    if msg.len() < len_at + 4 {
        return bad(format!(
            "{} bytes, too short for {samples} samples",
            msg.len()
        ));
    }
    let cfa_len = u32_at(msg, len_at) as usize;
    if cfa_len == 0 || cfa_len > MAX_CFA_LEN || msg.len() != len_at + 4 + cfa_len {
        return bad(format!(
            "CFA string of {cfa_len} bytes in a {}-byte message",
            msg.len()
        ));
    }
    let cfa = cache.parse(&msg[len_at + 4..len_at + 4 + cfa_len - 1])?;
    let format = FrameFormat {
        width,
        height,
        bit_depth,
        black_level,
        white_level,
        cfa,
    };
    format
        .validate()
        .map_err(|e| DecodeError(format!("raw frame message: {e}")))?;
    Ok(RawHeader {
        format,
        info: FrameInfo {
            meta,
            bracket_index,
            bracket_count,
        },
    })
}

/// Copies the samples of a raw-frame message (checked by [`decode_raw_header`]) into `out`,
/// which must hold exactly `width * height` samples.
pub fn decode_raw_samples(msg: &[u8], out: &mut [u16]) {
    let bytes = &msg[RAW_DATA_OFFSET..RAW_DATA_OFFSET + 2 * out.len()];
    for (v, b) in out.iter_mut().zip(bytes.chunks_exact(2)) {
        *v = u16::from_le_bytes([b[0], b[1]]);
    }
}

/// Schema name of the processed frames.
pub const PROCESSED_SCHEMA_NAME: &str = "foxglove.RawImage";

/// JSON Schema of `foxglove.RawImage` (the fields Foxglove's image panel reads).
pub const PROCESSED_SCHEMA: &str = r#"{"title":"foxglove.RawImage","description":"A raw image (mesopic processed frame, 8-bit RGB)","type":"object","properties":{"timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"width":{"type":"integer","minimum":0},"height":{"type":"integer","minimum":0},"encoding":{"type":"string"},"step":{"type":"integer","minimum":0},"data":{"type":"string","contentEncoding":"base64"}}}"#;

/// The `frame_id` of processed frames.
pub const FRAME_ID: &str = "mesopic_camera";

/// Base64 alphabet (RFC 4648, with padding), as JSON carries `bytes` fields.
const B64: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

fn base64_into(src: &[u8], out: &mut Vec<u8>) {
    for c in src.chunks(3) {
        let n = (u32::from(c[0]) << 16)
            | (u32::from(*c.get(1).unwrap_or(&0)) << 8)
            | u32::from(*c.get(2).unwrap_or(&0));
        out.push(B64[(n >> 18) as usize & 63]);
        out.push(B64[(n >> 12) as usize & 63]);
        out.push(if c.len() > 1 {
            B64[(n >> 6) as usize & 63]
        } else {
            b'='
        });
        out.push(if c.len() > 2 {
            B64[n as usize & 63]
        } else {
            b'='
        });
    }
}

/// Bytes of a processed message for a `width x height` RGB8 image (the JSON around the data is
/// under 256 bytes).
pub fn processed_message_capacity(width: usize, height: usize) -> usize {
    (3 * width * height).div_ceil(3) * 4 + 256
}

/// Encodes an 8-bit RGB image (`3 * width` bytes per row, packed) as `foxglove.RawImage` JSON
/// into `out` (cleared first).
pub fn encode_processed(
    rgb: &[u8],
    width: usize,
    height: usize,
    timestamp_ns: u64,
    out: &mut Vec<u8>,
) {
    out.clear();
    append_processed(rgb, width, height, timestamp_ns, out);
}

/// Appends a processed-frame message to `out` (at most [`processed_message_capacity`] bytes).
pub fn append_processed(
    rgb: &[u8],
    width: usize,
    height: usize,
    timestamp_ns: u64,
    out: &mut Vec<u8>,
) {
    let head = format_args!(
        "{{\"timestamp\":{{\"sec\":{},\"nsec\":{}}},\"frame_id\":\"{FRAME_ID}\",\"width\":{width},\"height\":{height},\"encoding\":\"rgb8\",\"step\":{},\"data\":\"",
        timestamp_ns / 1_000_000_000,
        timestamp_ns % 1_000_000_000,
        3 * width
    );
    std::io::Write::write_fmt(out, head).expect("writing to a Vec cannot fail");
    base64_into(rgb, out);
    out.extend_from_slice(b"\"}");
}

/// Schema name of the telemetry.
pub const TELEMETRY_SCHEMA_NAME: &str = "mesopic.Telemetry";

/// JSON Schema of a telemetry message.
pub const TELEMETRY_SCHEMA: &str = r#"{"title":"mesopic.Telemetry","description":"Per-frame state of the mesopic pipeline","type":"object","properties":{"timestamp_ns":{"type":"integer","description":"sensor timestamp of the frame, ns"},"sequence":{"type":"integer"},"l_cones":{"type":"number","description":"cone adaptation state, cd/m^2"},"l_rods":{"type":"number","description":"rod adaptation state, scotopic cd/m^2"},"goal_cones":{"type":"number","description":"cone goal threshold, cd/m^2"},"goal_rods":{"type":"number","description":"rod goal threshold, scotopic cd/m^2"},"saturated_pixels":{"type":"integer"},"dropped":{"type":"integer","description":"frames dropped so far"},"stages_ms":{"type":"object","additionalProperties":{"type":"number"},"description":"time spent in each pipeline stage, ms"}}}"#;

/// Most pipeline stages a telemetry message names (the pipeline has about ten).
pub const MAX_STAGES: usize = 16;

/// One frame's telemetry. Stage names are static strings (the pipeline's stage names).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Telemetry {
    /// Sensor timestamp of the frame, ns.
    pub timestamp_ns: u64,
    /// Sequence number of the frame.
    pub sequence: u64,
    /// Cone adaptation state, cd/m^2.
    pub l_cones: f64,
    /// Rod adaptation state, scotopic cd/m^2.
    pub l_rods: f64,
    /// Cone goal threshold, cd/m^2.
    pub goal_cones: f64,
    /// Rod goal threshold, scotopic cd/m^2.
    pub goal_rods: f64,
    /// Saturated pixels in the frame.
    pub saturated_pixels: u64,
    /// Frames dropped so far.
    pub dropped: u64,
    /// Per-stage times (name, ms); the first `n_stages` are used.
    pub stages: [(&'static str, f64); MAX_STAGES],
    /// Number of entries of `stages` in use.
    pub n_stages: usize,
}

impl Default for Telemetry {
    fn default() -> Self {
        Telemetry {
            timestamp_ns: 0,
            sequence: 0,
            l_cones: 0.0,
            l_rods: 0.0,
            goal_cones: 0.0,
            goal_rods: 0.0,
            saturated_pixels: 0,
            dropped: 0,
            stages: [("", 0.0); MAX_STAGES],
            n_stages: 0,
        }
    }
}

/// A JSON number: finite values as they are, NaN and infinities as `null` (JSON has none).
struct Num(f64);

impl std::fmt::Display for Num {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.0.is_finite() {
            write!(f, "{:e}", self.0)
        } else {
            f.write_str("null")
        }
    }
}

/// Writes a JSON string literal (quotes and escapes).
fn json_str(s: &str, out: &mut String) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

/// Encodes telemetry as JSON into `out` (cleared first).
pub fn encode_telemetry(t: &Telemetry, out: &mut String) {
    out.clear();
    let _ = write!(
        out,
        "{{\"timestamp_ns\":{},\"sequence\":{},\"l_cones\":{},\"l_rods\":{},\"goal_cones\":{},\"goal_rods\":{},\"saturated_pixels\":{},\"dropped\":{},\"stages_ms\":{{",
        t.timestamp_ns,
        t.sequence,
        Num(t.l_cones),
        Num(t.l_rods),
        Num(t.goal_cones),
        Num(t.goal_rods),
        t.saturated_pixels,
        t.dropped
    );
    for (i, (name, ms)) in t.stages[..t.n_stages.min(MAX_STAGES)].iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        json_str(name, out);
        let _ = write!(out, ":{}", Num(*ms));
    }
    out.push_str("}}");
}

/// Schema name of the scene truth.
pub const SCENE_SCHEMA_NAME: &str = "mesopic.SceneTruth";

/// JSON Schema of a scene-truth message.
pub const SCENE_SCHEMA: &str = r#"{"title":"mesopic.SceneTruth","description":"Ground truth of the mesopic virtual camera for one frame","type":"object","properties":{"timestamp_ns":{"type":"integer"},"sequence":{"type":"integer"},"scene_time_s":{"type":"number"},"white_cd_m2":{"type":"number","description":"photopic luminance of a perfect white diffuser at the brightest point of all lights, cd/m^2"},"white_scotopic_cd_m2":{"type":"number","description":"scotopic luminance of the same, scotopic cd/m^2"},"lights":{"type":"array","items":{"type":"object","properties":{"name":{"type":"string"},"white_cd_m2":{"type":"number"}}}}}}"#;

/// Most lights a scene has.
pub const MAX_LIGHTS: usize = 8;

/// The virtual camera's ground truth for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneTruth {
    /// Sensor timestamp, ns.
    pub timestamp_ns: u64,
    /// Sequence number.
    pub sequence: u64,
    /// Scene time, s.
    pub scene_time_s: f64,
    /// Photopic luminance of a perfect white diffuser lit by every light at its brightest.
    pub white_cd_m2: f64,
    /// Scotopic luminance of the same.
    pub white_scotopic_cd_m2: f64,
    /// Each light: name and the photopic luminance of a white diffuser at its brightest point.
    pub lights: [(&'static str, f64); MAX_LIGHTS],
    /// Entries of `lights` in use.
    pub n_lights: usize,
}

/// Encodes a scene-truth message as JSON into `out` (cleared first).
pub fn encode_scene(s: &SceneTruth, out: &mut String) {
    out.clear();
    let _ = write!(
        out,
        "{{\"timestamp_ns\":{},\"sequence\":{},\"scene_time_s\":{},\"white_cd_m2\":{},\"white_scotopic_cd_m2\":{},\"lights\":[",
        s.timestamp_ns,
        s.sequence,
        Num(s.scene_time_s),
        Num(s.white_cd_m2),
        Num(s.white_scotopic_cd_m2)
    );
    for (i, (name, y)) in s.lights[..s.n_lights.min(MAX_LIGHTS)].iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        out.push_str("{\"name\":");
        json_str(name, out);
        let _ = write!(out, ",\"white_cd_m2\":{}}}", Num(*y));
    }
    out.push_str("]}");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fmt(w: usize, h: usize, cfa: &str) -> FrameFormat {
        FrameFormat {
            width: w,
            height: h,
            bit_depth: 12,
            black_level: 64,
            white_level: 4000,
            cfa: CfaTile::parse(cfa).unwrap(),
        }
    }

    fn info(seq: u64) -> FrameInfo {
        FrameInfo {
            meta: FrameMeta {
                sequence: seq,
                timestamp_ns: 123_456_789_000 + seq,
                exposure_s: 1.0 / 480.0,
                analogue_gain: 2.5,
            },
            bracket_index: 1,
            bracket_count: 3,
        }
    }

    #[test]
    fn raw_message_layout_matches_the_documented_offsets() {
        // Worked by hand: 3x1 frame, samples 0x0102, 0x0304, 0x0506; 2x2 tile "RG/BP".
        let f = fmt(3, 1, "RGBP");
        let mut out = Vec::new();
        encode_raw(&f, &[0x0102, 0x0304, 0x0506], &info(7), &mut out);
        assert_eq!(&out[..4], &[0, 1, 0, 0]);
        assert_eq!(&out[4..12], &7u64.to_le_bytes());
        assert_eq!(&out[20..28], &(1.0f64 / 480.0).to_le_bytes());
        assert_eq!(&out[36..40], &3u32.to_le_bytes());
        assert_eq!(&out[44..46], &64u16.to_le_bytes());
        assert_eq!(&out[46..48], &4000u16.to_le_bytes());
        assert_eq!(&out[48..52], &[12, 1, 3, 0]);
        assert_eq!(&out[52..56], &3u32.to_le_bytes());
        assert_eq!(&out[56..62], &[0x02, 0x01, 0x04, 0x03, 0x06, 0x05]);
        // 62 - 4 = 58 is padded to 60 (CDR alignment of the string length), so the length
        // sits at 64: "RG/BP" + NUL = 6 bytes.
        assert_eq!(&out[62..64], &[0, 0]);
        assert_eq!(&out[64..68], &6u32.to_le_bytes());
        assert_eq!(&out[68..], b"RG/BP\0");
        assert_eq!(out.len(), raw_message_len(3, 5));
    }

    #[test]
    fn raw_messages_round_trip_and_corruption_is_an_error() {
        let f = fmt(8, 4, "SCF1WGWR");
        let data: Vec<u16> = (0..32).map(|i| (i * 97 % 4000) as u16).collect();
        let mut out = Vec::new();
        encode_raw(&f, &data, &info(42), &mut out);
        let h = decode_raw_header(&out).unwrap();
        assert_eq!(h.format, f);
        assert_eq!(h.info, info(42));
        let mut back = vec![0u16; 32];
        decode_raw_samples(&out, &mut back);
        assert_eq!(back, data);
        // Truncated, wrong header, wrong sample count: errors, not panics.
        assert!(decode_raw_header(&out[..out.len() - 3]).is_err());
        assert!(decode_raw_header(&out[..20]).is_err());
        let mut bad = out.clone();
        bad[1] = 0;
        assert!(decode_raw_header(&bad)
            .unwrap_err()
            .0
            .contains("CDR header"));
        let mut bad = out.clone();
        bad[52] = 31;
        assert!(decode_raw_header(&bad)
            .unwrap_err()
            .0
            .contains("31 samples"));
    }

    #[test]
    fn appended_messages_are_the_encoded_ones_after_any_prefix() {
        // The writer appends into its write buffer at any offset: the CDR alignment of the CFA
        // string is relative to the message, not the buffer. Odd frame sizes need padding.
        for (w, h) in [(3, 1), (5, 3), (2, 2)] {
            let f = fmt(w, h, "RGBP");
            let data: Vec<u16> = (0..(w * h) as u16).collect();
            let mut want = Vec::new();
            encode_raw(&f, &data, &info(3), &mut want);
            for prefix in 0..5 {
                let mut out = vec![0xAA; prefix];
                append_raw(&f, &data, &info(3), &mut out);
                assert_eq!(&out[prefix..], &want[..], "{w}x{h} after {prefix} bytes");
            }
        }
        let mut want = Vec::new();
        encode_processed(&[9, 8, 7], 1, 1, 42, &mut want);
        let mut out = b"xyz".to_vec();
        append_processed(&[9, 8, 7], 1, 1, 42, &mut out);
        assert_eq!(&out[3..], &want[..]);
    }

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (src, want) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            let mut out = Vec::new();
            base64_into(src.as_bytes(), &mut out);
            assert_eq!(String::from_utf8(out).unwrap(), want);
        }
    }

    #[test]
    fn json_messages_parse_back_with_their_values() {
        let mut t = Telemetry {
            timestamp_ns: 5,
            sequence: 9,
            l_cones: 1.5e3,
            l_rods: f64::NAN,
            saturated_pixels: 12,
            ..Telemetry::default()
        };
        t.stages[0] = ("demosaic", 2.25);
        t.stages[1] = ("we\"ird", 0.5);
        t.n_stages = 2;
        let mut s = String::new();
        encode_telemetry(&t, &mut s);
        let v: serde_json::Value = serde_json::from_str(&s).unwrap();
        assert_eq!(v["l_cones"].as_f64(), Some(1500.0));
        assert!(v["l_rods"].is_null());
        assert_eq!(v["stages_ms"]["demosaic"].as_f64(), Some(2.25));
        assert_eq!(v["stages_ms"]["we\"ird"].as_f64(), Some(0.5));
        let mut img = Vec::new();
        encode_processed(&[1, 2, 3, 4, 5, 6], 2, 1, 3_500_000_000, &mut img);
        let v: serde_json::Value = serde_json::from_slice(&img).unwrap();
        assert_eq!(v["timestamp"]["sec"], 3);
        assert_eq!(v["timestamp"]["nsec"], 500_000_000);
        assert_eq!(v["step"], 6);
        assert_eq!(v["data"], "AQIDBAUG");
        assert!(img.len() <= processed_message_capacity(2, 1));
        for schema in [PROCESSED_SCHEMA, TELEMETRY_SCHEMA, SCENE_SCHEMA] {
            let v: serde_json::Value = serde_json::from_str(schema).unwrap();
            assert_eq!(v["type"], "object");
        }
    }
}
