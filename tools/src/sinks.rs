//! Where rendered frames go: a folder of PNG frames (`DIR/frame_000000.png`, ...), a Y4M stream
//! (a file or stdout, to pipe into ffmpeg, gstreamer or mpv), the Linux framebuffer ([`fb`]:
//! `fb:/dev/fbN`, or a file standing in for it), an MCAP clip ([`McapRecorder`]: raw frames
//! always, processed frames and telemetry optional), or nowhere. Every sink is fed
//! from the caller's interleaved RGB8 buffer; its own buffers (the Y4M planes; the PNG file
//! name, filtered rows, compressor and compressed bytes) are made when it is created, so
//! writing a frame allocates nothing.
//!
//! Y4M is written full range (JPEG / BT.601 matrix, `XCOLORRANGE=FULL`), `C444` by default or
//! `C420jpeg` (chroma averaged over 2x2 pixels, centred as JPEG does), with the frame rate as
//! a rational `F<num>:<den>` ([`frame_rate`]).

use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use mesopic_platform::recording::{
    ClipWriter, FlushPolicy, RecordingOptions, SyncPolicy, Telemetry,
};
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};

use crate::error::CmdError;

pub mod fb;

/// Where `--display` / `--out` sends frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SinkSpec {
    /// A Y4M stream on stdout.
    Y4mStdout,
    /// A Y4M file.
    Y4mFile(PathBuf),
    /// A folder of PNG frames.
    PngDir(PathBuf),
    /// The Linux framebuffer, or a file standing in for it.
    Fb(fb::FbSpec),
    /// An MCAP clip: processed frames and telemetry, with the raw frames (`process --out`).
    Mcap(PathBuf),
    /// Frames are rendered and dropped (for benchmarks and status lines).
    None,
}

impl SinkSpec {
    /// Parses `run --display y4m:-|y4m:FILE|png:DIR|fb:/dev/fbN|fb:FILE?format=FMT&size=WxH|none`.
    pub fn parse_display(text: &str) -> Result<SinkSpec, CmdError> {
        let t = text.trim();
        if t == "none" {
            return Ok(SinkSpec::None);
        }
        let (scheme, rest) = t.split_once(':').unwrap_or((t, ""));
        match (scheme, rest) {
            ("y4m", "-") => Ok(SinkSpec::Y4mStdout),
            ("y4m" | "png", "") => Err(CmdError::Usage(format!(
                "--display {text:?}: {scheme}: needs a {}",
                if scheme == "y4m" {
                    "file or -"
                } else {
                    "folder"
                }
            ))),
            ("y4m", f) => Ok(SinkSpec::Y4mFile(PathBuf::from(f))),
            ("png", d) => Ok(SinkSpec::PngDir(PathBuf::from(d))),
            ("fb", f) => fb::FbSpec::parse(f)
                .map(SinkSpec::Fb)
                .map_err(|e| CmdError::Usage(format!("--display {text:?}: {e}"))),
            _ => Err(CmdError::Usage(format!(
                "--display {text:?}: expected y4m:-, y4m:FILE, png:DIR, fb:/dev/fbN or none"
            ))),
        }
    }

    /// Parses `process --out DIR/|OUT.y4m|OUT.mcap|-`: a name ending in `.y4m` (or `-`) is a
    /// Y4M stream, `.mcap` a clip of processed frames and telemetry; a name ending in `/`, an existing folder or a name without an extension is a
    /// PNG folder.
    pub fn parse_out(path: &Path) -> Result<SinkSpec, CmdError> {
        let text = path.to_string_lossy();
        if text == "-" {
            return Ok(SinkSpec::Y4mStdout);
        }
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if text.ends_with('/') || path.is_dir() || ext.is_none() {
            return Ok(SinkSpec::PngDir(path.to_path_buf()));
        }
        match ext.as_deref() {
            Some("y4m") => Ok(SinkSpec::Y4mFile(path.to_path_buf())),
            Some("mcap") => Ok(SinkSpec::Mcap(path.to_path_buf())),
            _ => Err(CmdError::Usage(format!(
                "--out {text}: expected a folder (DIR/) for PNG frames, OUT.y4m or OUT.mcap"
            ))),
        }
    }
}

/// Chroma layout of a Y4M stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Chroma {
    /// Full-resolution chroma (ffmpeg's `yuv444p`).
    #[default]
    C444,
    /// Chroma averaged over 2x2 pixels, JPEG siting (ffmpeg's `yuvj420p`).
    C420Jpeg,
}

impl Chroma {
    /// Parses `444` / `420jpeg` (also `C444`, `420`).
    pub fn parse(text: &str) -> Result<Chroma, CmdError> {
        match text.trim().to_ascii_lowercase().trim_start_matches('c') {
            "444" => Ok(Chroma::C444),
            "420" | "420jpeg" => Ok(Chroma::C420Jpeg),
            _ => Err(CmdError::Usage(format!(
                "--chroma {text:?}: expected 444 or 420jpeg"
            ))),
        }
    }

    fn tag(self) -> &'static str {
        match self {
            Chroma::C444 => "C444",
            Chroma::C420Jpeg => "C420jpeg",
        }
    }
}

/// A frame rate as the rational Y4M wants: whole rates exactly (`10:1`), the NTSC family as
/// `N*1000:1001` (29.97 -> `30000:1001`), simple fractions with a denominator up to
/// [`MAX_SIMPLE_DEN`] exactly (1/6 -> `1:6`, 12.5 -> `25:2`), anything else to a thousandth
/// of a frame per second, reduced. `None` for a rate that is not positive and finite.
pub fn frame_rate(fps: f64) -> Option<(u32, u32)> {
    if !(fps.is_finite() && fps > 0.0 && fps < 1e6) {
        return None;
    }
    // Relative tolerance of the snapping: timestamps in ns of a 1 kHz stream are exact to 1e-6.
    const TOL: f64 = 1e-4;
    let near = |v: f64| (v - v.round()).abs() <= TOL * v.max(1.0);
    if near(fps) && fps.round() >= 1.0 {
        return Some((fps.round() as u32, 1));
    }
    let ntsc = fps * 1.001;
    if near(ntsc) && ntsc.round() >= 1.0 {
        return Some((ntsc.round() as u32 * 1000, 1001));
    }
    for den in 2..=MAX_SIMPLE_DEN {
        let num = fps * f64::from(den);
        if near(num) && num.round() >= 1.0 {
            return Some((num.round() as u32, den));
        }
    }
    let num = (fps * 1000.0).round().max(1.0) as u64;
    let g = gcd(num, 1000);
    Some(((num / g) as u32, (1000 / g) as u32))
}

/// Largest denominator [`frame_rate`] tries before falling back to thousandths: covers the
/// slow timelapse rates (a frame every 2, 6, 60 s).
pub const MAX_SIMPLE_DEN: u32 = 120;

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

/// Fixed-point scale of the RGB -> YCbCr matrix: 16 fraction bits keep every coefficient to
/// better than 1e-5, far below one 8-bit step.
const FIX: i32 = 1 << 16;

/// JPEG (BT.601, full range) RGB -> YCbCr, rounded: (Y, Cb, Cr).
pub fn ycbcr(r: u8, g: u8, b: u8) -> (u8, u8, u8) {
    let (r, g, b) = (i32::from(r), i32::from(g), i32::from(b));
    let c = |k: f64| (k * f64::from(FIX)).round() as i32;
    let half = FIX / 2;
    let y = (c(0.299) * r + c(0.587) * g + c(0.114) * b + half) >> 16;
    let cb = (128 * FIX - c(0.168_736) * r - c(0.331_264) * g + c(0.5) * b + half) >> 16;
    let cr = (128 * FIX + c(0.5) * r - c(0.418_688) * g - c(0.081_312) * b + half) >> 16;
    let clamp = |v: i32| v.clamp(0, 255) as u8;
    (clamp(y), clamp(cb), clamp(cr))
}

use mesopic_platform::ErrorType;
/// A sink of RGB8 frames of one size: the platform's [`FrameSink`] trait, with the commands'
/// error ([`CmdError`] implements the platform's `Error`).
pub use mesopic_platform::FrameSink as Sink;

/// Every sink of the commands fails with a [`CmdError`].
pub type DynSink = Box<dyn Sink<Error = CmdError>>;

/// Opens the sink of `spec` for `width x height` frames at `fps` (Y4M only).
pub fn open(
    spec: &SinkSpec,
    width: usize,
    height: usize,
    fps: f64,
    chroma: Chroma,
) -> Result<DynSink, CmdError> {
    Ok(match spec {
        SinkSpec::Y4mStdout => Box::new(Y4mSink::new(
            Box::new(std::io::stdout().lock()),
            "stdout".into(),
            width,
            height,
            fps,
            chroma,
        )?),
        SinkSpec::Y4mFile(p) => {
            let f = File::create(p)
                .map_err(|e| CmdError::Usage(format!("{}: cannot create: {e}", p.display())))?;
            Box::new(Y4mSink::new(
                Box::new(f),
                p.display().to_string(),
                width,
                height,
                fps,
                chroma,
            )?)
        }
        SinkSpec::PngDir(d) => Box::new(PngDirSink::new(d, width, height)?),
        SinkSpec::Fb(spec) => Box::new(fb::FbSink::open(spec, width, height)?),
        // The clip is written by an `McapRecorder` next to the sink (it needs the raw frames
        // and telemetry too); as a display it is no sink.
        SinkSpec::Mcap(_) | SinkSpec::None => Box::new(NullSink { frames: 0 }),
    })
}

/// Check shared by the sinks: the caller's frame has the sink's size.
fn check_len(rgb: &[u8], width: usize, height: usize) -> Result<(), CmdError> {
    if rgb.len() != 3 * width * height {
        return Err(CmdError::Runtime(format!(
            "frame of {} bytes; the sink was opened for {width}x{height} RGB8 ({} bytes)",
            rgb.len(),
            3 * width * height
        )));
    }
    Ok(())
}

/// A YUV4MPEG2 stream.
pub struct Y4mSink {
    out: BufWriter<Box<dyn Write>>,
    name: String,
    width: usize,
    height: usize,
    chroma: Chroma,
    /// Y, then Cb, then Cr, each plane contiguous: one `write_all` per frame.
    planes: Vec<u8>,
    frames: u64,
}

impl Y4mSink {
    /// Writes the stream header to `out`. `name` is for messages.
    pub fn new(
        out: Box<dyn Write>,
        name: String,
        width: usize,
        height: usize,
        fps: f64,
        chroma: Chroma,
    ) -> Result<Y4mSink, CmdError> {
        let (num, den) = frame_rate(fps).ok_or_else(|| {
            CmdError::Usage(format!(
                "{name}: frame rate {fps}: expected a positive rate"
            ))
        })?;
        let (cw, ch) = chroma_size(chroma, width, height);
        let mut out = BufWriter::new(out);
        writeln!(
            out,
            "YUV4MPEG2 W{width} H{height} F{num}:{den} Ip A1:1 {} XCOLORRANGE=FULL",
            chroma.tag()
        )
        .map_err(|e| CmdError::Runtime(format!("{name}: cannot write: {e}")))?;
        Ok(Y4mSink {
            out,
            name,
            width,
            height,
            chroma,
            planes: vec![0; width * height + 2 * cw * ch],
            frames: 0,
        })
    }
}

fn chroma_size(chroma: Chroma, width: usize, height: usize) -> (usize, usize) {
    match chroma {
        Chroma::C444 => (width, height),
        Chroma::C420Jpeg => (width.div_ceil(2), height.div_ceil(2)),
    }
}

impl ErrorType for Y4mSink {
    type Error = CmdError;
}

impl Sink for Y4mSink {
    fn write(&mut self, rgb: &[u8]) -> Result<(), CmdError> {
        check_len(rgb, self.width, self.height)?;
        let (w, h) = (self.width, self.height);
        let (cw, ch) = chroma_size(self.chroma, w, h);
        let (yp, rest) = self.planes.split_at_mut(w * h);
        let (up, vp) = rest.split_at_mut(cw * ch);
        match self.chroma {
            Chroma::C444 => {
                for (i, px) in rgb.chunks_exact(3).enumerate() {
                    let (y, u, v) = ycbcr(px[0], px[1], px[2]);
                    yp[i] = y;
                    up[i] = u;
                    vp[i] = v;
                }
            }
            Chroma::C420Jpeg => {
                for (i, px) in rgb.chunks_exact(3).enumerate() {
                    yp[i] = ycbcr(px[0], px[1], px[2]).0;
                }
                for cy in 0..ch {
                    for cx in 0..cw {
                        // Average the RGB of the (up to) 2x2 pixels, then convert.
                        let (mut sum, mut n) = ([0u32; 3], 0u32);
                        for y in 2 * cy..(2 * cy + 2).min(h) {
                            for x in 2 * cx..(2 * cx + 2).min(w) {
                                let p = &rgb[3 * (y * w + x)..3 * (y * w + x) + 3];
                                for c in 0..3 {
                                    sum[c] += u32::from(p[c]);
                                }
                                n += 1;
                            }
                        }
                        let avg = |s: u32| ((s + n / 2) / n) as u8;
                        let (_, u, v) = ycbcr(avg(sum[0]), avg(sum[1]), avg(sum[2]));
                        up[cy * cw + cx] = u;
                        vp[cy * cw + cx] = v;
                    }
                }
            }
        }
        let io = |e: std::io::Error| CmdError::Runtime(format!("{}: cannot write: {e}", self.name));
        self.out.write_all(b"FRAME\n").map_err(io)?;
        self.out.write_all(&self.planes).map_err(io)?;
        self.frames += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), CmdError> {
        self.out
            .flush()
            .map_err(|e| CmdError::Runtime(format!("{}: cannot write: {e}", self.name)))
    }

    fn frames(&self) -> u64 {
        self.frames
    }
}

/// A folder of PNG frames, `frame_000000.png` on. The PNG is written here (signature, IHDR,
/// one IDAT, IEND; 8-bit RGB, the Sub filter on every row, zlib by `miniz_oxide` at its fastest
/// level) so that the filtered rows, the compressor and the compressed bytes all live in
/// buffers made once.
pub struct PngDirSink {
    dir: String,
    /// The file name of the next frame, rewritten in place (capacity reserved once).
    name: String,
    width: usize,
    height: usize,
    /// Filter byte + filtered row, for every row.
    filtered: Vec<u8>,
    /// The zlib stream of the frame.
    zlib: Vec<u8>,
    deflate: Box<miniz_oxide::deflate::core::CompressorOxide>,
    frames: u64,
}

/// Characters reserved for a frame's path beyond the folder: `/frame_` + up to 20 digits +
/// `.png` fits in 32.
const NAME_RESERVE: usize = 32;

/// zlib compression level: 1, the fastest; frames are written at video rate, and the Sub
/// filter already does most of the work on smooth images.
const PNG_LEVEL: i32 = 1;

/// zlib window bits: 15, the largest window (positive = with the zlib header PNG needs).
const ZLIB_WINDOW_BITS: i32 = 15;

/// PNG filter type 1 (Sub): each byte minus the byte of the pixel to its left.
const FILTER_SUB: u8 = 1;

/// CRC-32 (ISO 3309, as PNG uses it) table for the reflected polynomial 0xEDB88320.
const CRC_TABLE: [u32; 256] = {
    let mut t = [0u32; 256];
    let mut n = 0;
    while n < 256 {
        let mut c = n as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
            k += 1;
        }
        t[n] = c;
        n += 1;
    }
    t
};

/// Continues a CRC-32 over `bytes` (start with `0xFFFF_FFFF`, finish with `!crc`).
fn crc_update(mut crc: u32, bytes: &[u8]) -> u32 {
    for &b in bytes {
        crc = CRC_TABLE[((crc ^ u32::from(b)) & 0xFF) as usize] ^ (crc >> 8);
    }
    crc
}

/// Writes one PNG chunk: length, type, data, CRC of type and data.
fn write_chunk(out: &mut impl Write, kind: &[u8; 4], data: &[u8]) -> std::io::Result<()> {
    let len = u32::try_from(data.len())
        .map_err(|_| std::io::Error::other("PNG chunk longer than 4 GiB"))?;
    out.write_all(&len.to_be_bytes())?;
    out.write_all(kind)?;
    out.write_all(data)?;
    let crc = !crc_update(crc_update(0xFFFF_FFFF, kind), data);
    out.write_all(&crc.to_be_bytes())
}

impl PngDirSink {
    /// Creates the folder (and its parents) if needed.
    pub fn new(dir: &Path, width: usize, height: usize) -> Result<PngDirSink, CmdError> {
        use miniz_oxide::deflate::core::{create_comp_flags_from_zip_params, CompressorOxide};
        std::fs::create_dir_all(dir).map_err(|e| {
            CmdError::Usage(format!("{}: cannot create the folder: {e}", dir.display()))
        })?;
        let dir_s = dir.to_string_lossy().trim_end_matches('/').to_string();
        let raw = height * (1 + 3 * width);
        Ok(PngDirSink {
            name: String::with_capacity(dir_s.len() + NAME_RESERVE),
            dir: dir_s,
            width,
            height,
            filtered: vec![0; raw],
            // Worst case of deflate on incompressible data: stored blocks of 64 KiB with 5
            // bytes each, plus the zlib header and checksum, plus slack.
            zlib: vec![0; raw + 5 * (raw / 65_535 + 1) + 64],
            deflate: Box::new(CompressorOxide::new(create_comp_flags_from_zip_params(
                PNG_LEVEL,
                ZLIB_WINDOW_BITS,
                0,
            ))),
            frames: 0,
        })
    }

    /// Filters and compresses `rgb`; returns the length of the zlib stream.
    fn encode(&mut self, rgb: &[u8]) -> Result<usize, String> {
        use miniz_oxide::deflate::core::{compress, TDEFLFlush, TDEFLStatus};
        let w3 = 3 * self.width;
        for (src, dst) in rgb
            .chunks_exact(w3)
            .zip(self.filtered.chunks_exact_mut(1 + w3))
        {
            dst[0] = FILTER_SUB;
            dst[1..4].copy_from_slice(&src[..3]);
            for i in 3..w3 {
                dst[1 + i] = src[i].wrapping_sub(src[i - 3]);
            }
        }
        self.deflate.reset();
        let (status, used, written) = compress(
            &mut self.deflate,
            &self.filtered,
            &mut self.zlib,
            TDEFLFlush::Finish,
        );
        if status != TDEFLStatus::Done || used != self.filtered.len() {
            return Err(format!("PNG compression stopped ({status:?})"));
        }
        Ok(written)
    }
}

impl ErrorType for PngDirSink {
    type Error = CmdError;
}

impl Sink for PngDirSink {
    fn write(&mut self, rgb: &[u8]) -> Result<(), CmdError> {
        check_len(rgb, self.width, self.height)?;
        self.name.clear();
        let _ = write!(self.name, "{}/frame_{:06}.png", self.dir, self.frames);
        let n = self
            .encode(rgb)
            .map_err(|e| CmdError::Runtime(format!("{}: {e}", self.name)))?;
        let mut ihdr = [0u8; 13];
        ihdr[..4].copy_from_slice(&(self.width as u32).to_be_bytes());
        ihdr[4..8].copy_from_slice(&(self.height as u32).to_be_bytes());
        // Bit depth 8, colour type 2 (RGB), deflate, adaptive filtering, no interlace.
        ihdr[8..].copy_from_slice(&[8, 2, 0, 0, 0]);
        let result = File::create(&self.name).and_then(|mut f| {
            f.write_all(b"\x89PNG\r\n\x1a\n")?;
            write_chunk(&mut f, b"IHDR", &ihdr)?;
            write_chunk(&mut f, b"IDAT", &self.zlib[..n])?;
            write_chunk(&mut f, b"IEND", &[])
        });
        result.map_err(|e| CmdError::Runtime(format!("{}: cannot write: {e}", self.name)))?;
        self.frames += 1;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), CmdError> {
        Ok(())
    }

    fn frames(&self) -> u64 {
        self.frames
    }
}

/// Drops every frame.
pub struct NullSink {
    frames: u64,
}

impl ErrorType for NullSink {
    type Error = CmdError;
}

impl Sink for NullSink {
    fn write(&mut self, _rgb: &[u8]) -> Result<(), CmdError> {
        self.frames += 1;
        Ok(())
    }
    fn finish(&mut self) -> Result<(), CmdError> {
        Ok(())
    }
    fn frames(&self) -> u64 {
        self.frames
    }
}

/// A recording's chunk is closed once its first frame is this old, whatever the frame rate: a
/// killed recorder loses at most about this much of the stream (docs/robustness.md).
const RECORD_CHUNK_AGE: std::time::Duration = std::time::Duration::from_secs(1);
/// Closed chunks are synced to the disk at most this often: a power loss loses at most about
/// this plus one chunk, and a field recorder's card sees one sync a second, not one per frame.
const RECORD_SYNC: std::time::Duration = std::time::Duration::from_secs(1);

/// The MCAP recorder sink: a [`ClipWriter`] with the raw channel always and the processed and
/// telemetry channels when asked for; its message buffers are reserved when it is created, so
/// recording a frame allocates nothing.
pub struct McapRecorder {
    writer: Option<ClipWriter>,
    path: PathBuf,
    processed: bool,
    telemetry: bool,
}

impl McapRecorder {
    /// Creates `path` for raw frames of `format`; `processed` adds the `foxglove.RawImage`
    /// channel of that size, `telemetry` the telemetry channel; `metadata` goes into the
    /// clip's `mesopic.clip` record.
    pub fn create(
        path: &Path,
        format: FrameFormat,
        processed: Option<(usize, usize)>,
        telemetry: bool,
        metadata: std::collections::BTreeMap<String, String>,
    ) -> Result<McapRecorder, CmdError> {
        let options = RecordingOptions {
            processed,
            telemetry,
            metadata,
            ..RecordingOptions::default()
        };
        let policy = FlushPolicy {
            every_frames: options.flush_every_frames,
            every: Some(RECORD_CHUNK_AGE),
            sync: SyncPolicy::AtMostEvery(RECORD_SYNC),
        };
        let writer =
            ClipWriter::create_with_policy(path, format, &options, policy).map_err(|e| {
                if e.is_bad_input() {
                    CmdError::Usage(e.to_string())
                } else {
                    CmdError::Runtime(e.to_string())
                }
            })?;
        Ok(McapRecorder {
            writer: Some(writer),
            path: path.to_path_buf(),
            processed: processed.is_some(),
            telemetry,
        })
    }

    fn writer(&mut self) -> Result<&mut ClipWriter, CmdError> {
        let path = &self.path;
        self.writer
            .as_mut()
            .ok_or_else(|| CmdError::Runtime(format!("{}: already finished", path.display())))
    }

    /// Appends a raw frame.
    pub fn raw(&mut self, buf: &RawFrameBuf, info: &FrameInfo) -> Result<(), CmdError> {
        self.writer()?
            .write_raw(buf, info)
            .map_err(|e| CmdError::Runtime(e.to_string()))
    }

    /// Appends a processed frame (if the clip has the channel).
    pub fn processed(&mut self, rgb: &[u8], timestamp_ns: u64) -> Result<(), CmdError> {
        if !self.processed {
            return Ok(());
        }
        self.writer()?
            .write_processed(rgb, timestamp_ns)
            .map_err(|e| CmdError::Runtime(e.to_string()))
    }

    /// Appends a telemetry message (if the clip has the channel).
    pub fn telemetry(&mut self, t: &Telemetry) -> Result<(), CmdError> {
        if !self.telemetry {
            return Ok(());
        }
        self.writer()?
            .write_telemetry(t)
            .map_err(|e| CmdError::Runtime(e.to_string()))
    }

    /// Writes the summary and closes the file; returns the raw frame count.
    pub fn finish(&mut self) -> Result<u64, CmdError> {
        match self.writer.take() {
            Some(w) => w.finish().map_err(|e| CmdError::Runtime(e.to_string())),
            None => Ok(0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_exact_rationals() {
        assert_eq!(frame_rate(10.0), Some((10, 1)));
        assert_eq!(frame_rate(25.000_01), Some((25, 1)));
        assert_eq!(frame_rate(30000.0 / 1001.0), Some((30000, 1001)));
        assert_eq!(frame_rate(12.5), Some((25, 2)));
        assert_eq!(frame_rate(0.5), Some((1, 2)));
        assert_eq!(frame_rate(1.0 / 6.0), Some((1, 6)));
        assert_eq!(frame_rate(1.0 / 60.0), Some((1, 60)));
        assert_eq!(frame_rate(0.1234), Some((123, 1000)));
        assert_eq!(frame_rate(0.0), None);
        assert_eq!(frame_rate(f64::NAN), None);
    }

    #[test]
    fn jpeg_matrix_known_answers() {
        // Worked by hand from the JFIF equations.
        assert_eq!(ycbcr(255, 255, 255), (255, 128, 128));
        assert_eq!(ycbcr(0, 0, 0), (0, 128, 128));
        // Red: Y = 0.299 * 255 = 76.2; Cb = 128 - 0.168736 * 255 = 84.97; Cr = 255.5 -> 255.
        assert_eq!(ycbcr(255, 0, 0), (76, 85, 255));
        // Blue: Y = 29.07; Cb = 255.5 -> 255; Cr = 128 - 20.73 = 107.3.
        assert_eq!(ycbcr(0, 0, 255), (29, 255, 107));
    }

    /// A `Write` that hands its bytes to a shared vector.
    #[derive(Clone, Default)]
    struct Shared(std::rc::Rc<std::cell::RefCell<Vec<u8>>>);
    impl Write for Shared {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.borrow_mut().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn y4m_420_layout_and_averaging() {
        let out = Shared::default();
        let mut s = Y4mSink::new(
            Box::new(out.clone()),
            "test".into(),
            3,
            2,
            10.0,
            Chroma::C420Jpeg,
        )
        .unwrap();
        // Row 0: red, red, white; row 1: red, red, white. Chroma 2x1: left block red, right
        // block white.
        let rgb = [
            255, 0, 0, 255, 0, 0, 255, 255, 255, 255, 0, 0, 255, 0, 0, 255, 255, 255,
        ];
        s.write(&rgb).unwrap();
        s.finish().unwrap();
        let bytes = out.0.borrow().clone();
        let header = b"YUV4MPEG2 W3 H2 F10:1 Ip A1:1 C420jpeg XCOLORRANGE=FULL\nFRAME\n";
        assert_eq!(&bytes[..header.len()], header);
        let body = &bytes[header.len()..];
        assert_eq!(body, [76, 76, 255, 76, 76, 255, 85, 128, 255, 128]);
        assert!(s.write(&rgb[..9]).is_err(), "a frame of the wrong size");
    }

    #[test]
    fn png_frames_decode_to_the_same_pixels() {
        let d = crate::scratch::scratch_dir("sinks-png");
        let (w, h) = (37, 11);
        let mut sink = PngDirSink::new(&d, w, h).unwrap();
        // Two frames: a smooth ramp (compressible) and a hashed noise (incompressible).
        let ramp: Vec<u8> = (0..3 * w * h).map(|i| (i % 251) as u8).collect();
        let noise: Vec<u8> = (0..(3 * w * h) as u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        sink.write(&ramp).unwrap();
        sink.write(&noise).unwrap();
        assert_eq!(sink.frames(), 2);
        for (i, want) in [ramp, noise].iter().enumerate() {
            let img = image::open(d.join(format!("frame_{i:06}.png")))
                .unwrap()
                .to_rgb8();
            assert_eq!((img.width(), img.height()), (w as u32, h as u32));
            assert_eq!(img.as_raw(), want, "frame {i}");
        }
        // The CRC-32 check value of the standard: "123456789" -> 0xCBF43926.
        assert_eq!(!crc_update(0xFFFF_FFFF, b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn display_and_out_specs() {
        assert_eq!(
            SinkSpec::parse_display("y4m:-").unwrap(),
            SinkSpec::Y4mStdout
        );
        assert_eq!(
            SinkSpec::parse_display("png:out/x").unwrap(),
            SinkSpec::PngDir("out/x".into())
        );
        assert_eq!(SinkSpec::parse_display("none").unwrap(), SinkSpec::None);
        assert_eq!(
            SinkSpec::parse_display("fb:/dev/fb0").unwrap(),
            SinkSpec::Fb(fb::FbSpec {
                path: "/dev/fb0".into(),
                file: None
            })
        );
        for bad in ["png:", "y4m", "jpeg:x", "fb:", "fb:x?format=rgb"] {
            assert_eq!(
                SinkSpec::parse_display(bad).unwrap_err().exit_code(),
                2,
                "{bad}"
            );
        }
        assert_eq!(
            SinkSpec::parse_out(Path::new("a/b.y4m")).unwrap(),
            SinkSpec::Y4mFile("a/b.y4m".into())
        );
        assert_eq!(
            SinkSpec::parse_out(Path::new("frames/")).unwrap(),
            SinkSpec::PngDir("frames/".into())
        );
        assert_eq!(
            SinkSpec::parse_out(Path::new("x.mcap")).unwrap(),
            SinkSpec::Mcap("x.mcap".into())
        );
        assert!(SinkSpec::parse_out(Path::new("x.txt")).is_err());
    }
}
