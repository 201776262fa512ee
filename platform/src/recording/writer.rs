//! The clip writer: an MCAP file with the raw channel always, and the processed, telemetry and
//! scene channels when asked for. Chunked and uncompressed; every [`RecordingOptions::
//! flush_every_frames`] raw frames the current chunk is closed and the file flushed, so a crash
//! loses at most that many frames (plus whatever the OS had not yet written).

use super::schema::{self, SceneTruth, Telemetry};
use super::ClipError;
use crate::source::{FrameFormat, FrameInfo, RawFrameBuf};
use mcap::records::MessageHeader;
use mcap::WriteOptions;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Default target chunk size: 4 MiB holds two full 1320x736 raw frames; bigger chunks only
/// delay what a reader of a crashed file can recover.
pub const DEFAULT_CHUNK_SIZE: u64 = 4 << 20;

/// Default flush interval in raw frames: at 30 fps a crash loses at most a third of a second.
pub const DEFAULT_FLUSH_EVERY: u32 = 10;

/// I/O buffer of the file writer: large sequential writes, about one raw frame.
const FILE_BUFFER: usize = 2 << 20;

/// How a clip is written.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordingOptions {
    /// Target uncompressed chunk size, bytes: a chunk is closed once it grows past this.
    pub chunk_size: u64,
    /// Close the chunk and flush the file every this many raw frames (0 = only at the end).
    pub flush_every_frames: u32,
    /// Add the `/mesopic/processed` channel (foxglove.RawImage, rgb8) of this size.
    pub processed: Option<(usize, usize)>,
    /// Add the `/mesopic/telemetry` channel.
    pub telemetry: bool,
    /// Add the `/mesopic/scene` channel (virtual camera ground truth).
    pub scene: bool,
    /// Key/value pairs stored in a `mesopic.clip` metadata record (scenario, seed, ...).
    pub metadata: BTreeMap<String, String>,
}

impl Default for RecordingOptions {
    fn default() -> Self {
        RecordingOptions {
            chunk_size: DEFAULT_CHUNK_SIZE,
            flush_every_frames: DEFAULT_FLUSH_EVERY,
            processed: None,
            telemetry: false,
            scene: false,
            metadata: BTreeMap::new(),
        }
    }
}

/// Name of the metadata record describing a clip.
pub const CLIP_METADATA_NAME: &str = "mesopic.clip";

/// Writes a clip. Buffers are reserved in [`ClipWriter::create`]; [`ClipWriter::finish`] writes
/// the summary (dropping the writer finishes too, silently).
pub struct ClipWriter {
    mcap: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    format: FrameFormat,
    raw_channel: u16,
    processed_channel: Option<(u16, usize, usize)>,
    telemetry_channel: Option<u16>,
    scene_channel: Option<u16>,
    bytes: Vec<u8>,
    text: String,
    flush_every: u32,
    since_flush: u32,
    frames: u64,
    message_seq: u32,
}

impl ClipWriter {
    /// Creates `path` for frames of `format`.
    pub fn create(
        path: &Path,
        format: FrameFormat,
        options: &RecordingOptions,
    ) -> Result<ClipWriter, ClipError> {
        format
            .validate()
            .map_err(|e| ClipError::Format(format!("{}: {e}", path.display())))?;
        let io = |e: mcap::McapError| ClipError::Io(format!("{}: {e}", path.display()));
        let file = File::create(path)
            .map_err(|e| ClipError::Io(format!("{}: cannot create: {e}", path.display())))?;
        let mut mcap = WriteOptions::new()
            .compression(None)
            .chunk_size(Some(options.chunk_size.max(1)))
            .profile("")
            .library(concat!("mesopic-platform/", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(FILE_BUFFER, file))
            .map_err(io)?;
        let mut meta = BTreeMap::new();
        meta.insert("width".to_string(), format.width.to_string());
        meta.insert("height".to_string(), format.height.to_string());
        meta.insert("bit_depth".to_string(), format.bit_depth.to_string());
        meta.insert("black_level".to_string(), format.black_level.to_string());
        meta.insert("white_level".to_string(), format.white_level.to_string());
        meta.insert("cfa".to_string(), format.cfa.to_string());
        let raw_schema = mcap
            .add_schema(
                schema::RAW_SCHEMA_NAME,
                "ros2msg",
                schema::RAW_SCHEMA.as_bytes(),
            )
            .map_err(io)?;
        let raw_channel = mcap
            .add_channel(raw_schema, schema::RAW_TOPIC, "cdr", &meta)
            .map_err(io)?;
        let json_channel = |mcap: &mut mcap::Writer<_>, name: &str, body: &str, topic: &str| {
            let id = mcap.add_schema(name, "jsonschema", body.as_bytes())?;
            mcap.add_channel(id, topic, "json", &BTreeMap::new())
        };
        let processed_channel = match options.processed {
            Some((w, h)) => Some((
                json_channel(
                    &mut mcap,
                    schema::PROCESSED_SCHEMA_NAME,
                    schema::PROCESSED_SCHEMA,
                    schema::PROCESSED_TOPIC,
                )
                .map_err(io)?,
                w,
                h,
            )),
            None => None,
        };
        let telemetry_channel = if options.telemetry {
            Some(
                json_channel(
                    &mut mcap,
                    schema::TELEMETRY_SCHEMA_NAME,
                    schema::TELEMETRY_SCHEMA,
                    schema::TELEMETRY_TOPIC,
                )
                .map_err(io)?,
            )
        } else {
            None
        };
        let scene_channel = if options.scene {
            Some(
                json_channel(
                    &mut mcap,
                    schema::SCENE_SCHEMA_NAME,
                    schema::SCENE_SCHEMA,
                    schema::SCENE_TOPIC,
                )
                .map_err(io)?,
            )
        } else {
            None
        };
        if !options.metadata.is_empty() {
            mcap.write_metadata(&mcap::records::Metadata {
                name: CLIP_METADATA_NAME.to_string(),
                metadata: options.metadata.clone(),
            })
            .map_err(io)?;
        }
        let processed_bytes = options
            .processed
            .map_or(0, |(w, h)| schema::processed_message_capacity(w, h));
        Ok(ClipWriter {
            mcap,
            path: path.to_path_buf(),
            format,
            raw_channel,
            processed_channel,
            telemetry_channel,
            scene_channel,
            bytes: Vec::with_capacity(schema::raw_message_capacity(&format).max(processed_bytes)),
            text: String::with_capacity(4096),
            flush_every: options.flush_every_frames,
            since_flush: 0,
            frames: 0,
            message_seq: 0,
        })
    }

    fn io(&self, e: mcap::McapError) -> ClipError {
        ClipError::Io(format!("{}: {e}", self.path.display()))
    }

    fn header(&mut self, channel_id: u16, timestamp_ns: u64) -> MessageHeader {
        self.message_seq = self.message_seq.wrapping_add(1);
        MessageHeader {
            channel_id,
            sequence: self.message_seq,
            log_time: timestamp_ns,
            publish_time: timestamp_ns,
        }
    }

    /// Appends one raw frame (its size must be the clip's).
    pub fn write_raw(&mut self, frame: &RawFrameBuf, info: &FrameInfo) -> Result<(), ClipError> {
        if frame.width() != self.format.width || frame.height() != self.format.height {
            return Err(ClipError::Format(format!(
                "{}: frame is {}x{}, the clip holds {}x{}",
                self.path.display(),
                frame.width(),
                frame.height(),
                self.format.width,
                self.format.height
            )));
        }
        schema::encode_raw(frame.format(), frame.data(), info, &mut self.bytes);
        let header = self.header(self.raw_channel, info.meta.timestamp_ns);
        self.mcap
            .write_to_known_channel(&header, &self.bytes)
            .map_err(|e| self.io(e))?;
        self.frames += 1;
        self.since_flush += 1;
        if self.flush_every > 0 && self.since_flush >= self.flush_every {
            self.flush()?;
        }
        Ok(())
    }

    /// Appends one processed frame: packed 8-bit RGB of the size given in the options.
    pub fn write_processed(&mut self, rgb: &[u8], timestamp_ns: u64) -> Result<(), ClipError> {
        let Some((id, w, h)) = self.processed_channel else {
            return Err(ClipError::Format(format!(
                "{}: the clip was created without the processed channel",
                self.path.display()
            )));
        };
        if rgb.len() != 3 * w * h {
            return Err(ClipError::Format(format!(
                "{}: processed frame of {} bytes; {w}x{h} rgb8 needs {}",
                self.path.display(),
                rgb.len(),
                3 * w * h
            )));
        }
        schema::encode_processed(rgb, w, h, timestamp_ns, &mut self.bytes);
        let header = self.header(id, timestamp_ns);
        self.mcap
            .write_to_known_channel(&header, &self.bytes)
            .map_err(|e| self.io(e))
    }

    /// Appends one telemetry message.
    pub fn write_telemetry(&mut self, t: &Telemetry) -> Result<(), ClipError> {
        let Some(id) = self.telemetry_channel else {
            return Err(ClipError::Format(format!(
                "{}: the clip was created without the telemetry channel",
                self.path.display()
            )));
        };
        schema::encode_telemetry(t, &mut self.text);
        let header = self.header(id, t.timestamp_ns);
        self.mcap
            .write_to_known_channel(&header, self.text.as_bytes())
            .map_err(|e| self.io(e))
    }

    /// Appends one scene-truth message.
    pub fn write_scene(&mut self, s: &SceneTruth) -> Result<(), ClipError> {
        let Some(id) = self.scene_channel else {
            return Err(ClipError::Format(format!(
                "{}: the clip was created without the scene channel",
                self.path.display()
            )));
        };
        schema::encode_scene(s, &mut self.text);
        let header = self.header(id, s.timestamp_ns);
        self.mcap
            .write_to_known_channel(&header, self.text.as_bytes())
            .map_err(|e| self.io(e))
    }

    /// Closes the current chunk and flushes the file: everything written so far survives a
    /// crash from here on.
    pub fn flush(&mut self) -> Result<(), ClipError> {
        self.since_flush = 0;
        self.mcap.flush().map_err(|e| self.io(e))
    }

    /// Raw frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Writes the summary, footer and end magic, and flushes. Returns the raw frame count.
    pub fn finish(mut self) -> Result<u64, ClipError> {
        self.mcap.finish().map_err(|e| self.io(e))?;
        let (frames, path) = (self.frames, self.path);
        std::io::Write::flush(&mut self.mcap.into_inner())
            .map_err(|e| ClipError::Io(format!("{}: {e}", path.display())))?;
        Ok(frames)
    }
}
