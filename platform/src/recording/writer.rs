//! The clip writer: an MCAP file with the raw channel always, and the processed, telemetry and
//! scene channels when asked for. Chunked and uncompressed. When a chunk is closed, and so how
//! much a crash can lose, is the writer's [`FlushPolicy`]:
//!
//! - a chunk is closed after [`FlushPolicy::every_frames`] raw frames, once it holds more than
//!   [`RecordingOptions::chunk_size`] bytes, or once its first frame is [`FlushPolicy::every`]
//!   old (wall clock), whichever comes first; closing writes the chunk's real header and its
//!   message indexes and hands every byte to the OS;
//! - [`FlushPolicy::sync`] says when closed chunks are also forced to the disk (`fsync`).
//!
//! Data-loss bound (the guarantees of `docs/robustness.md`):
//!
//! - **the process dies** (SIGKILL, abort, panic) while the OS keeps running: every frame whose
//!   bytes reached the OS is recovered by [`super::ClipReader`] (it salvages the whole messages
//!   of a chunk that was never closed). Lost are only frames still in this process's write
//!   buffer: never more than the frames since the last chunk close, i.e. at most
//!   `every_frames` frames and at most `every` of wall time;
//! - **power loss or a kernel crash**: frames in chunks that were synced survive. With
//!   [`SyncPolicy::EveryChunk`] at most one chunk is lost (`every_frames` frames / `every`);
//!   with [`SyncPolicy::AtMostEvery`]`(d)` at most `d` plus one chunk; with
//!   [`SyncPolicy::Never`] (the default of [`ClipWriter::create`]) whatever the kernel had not
//!   yet written back (on Linux typically up to about 30 s of dirty pages);
//! - **disk full, file-size limit or a write error**: the call returns a clear
//!   [`ClipError::Io`] (see [`ClipWriter::failure`] for the kind), the file is cut back to the
//!   end of the last complete chunk and closed with a Data End record, a footer and the end
//!   magic, so every MCAP reader opens it; the frames after that chunk (at most one chunk) are
//!   lost. Every later write returns the same error.
//!
//! The file is written by our own MCAP writer ([`super::mcap_writer`]), whose buffers are all
//! reserved by [`ClipWriter::create`]: writing a frame (raw, processed, telemetry, scene),
//! closing a chunk and syncing allocate nothing (`platform/tests/no_alloc.rs` counts). A raw
//! frame is encoded straight into the write buffer, so its samples are copied once.

use super::mcap_writer::{self, McapOut, MAGIC};
use super::schema::{self, SceneTruth, Telemetry};
use super::ClipError;
use crate::source::{FrameFormat, FrameInfo, RawFrameBuf};
use std::collections::BTreeMap;
use std::fs::File;
use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Default target chunk size: 4 MiB holds two full 1320x736 raw frames; bigger chunks only
/// delay what a reader of a crashed file can recover.
pub const DEFAULT_CHUNK_SIZE: u64 = 4 << 20;

/// Default flush interval in raw frames: at 30 fps a crash loses at most a third of a second.
pub const DEFAULT_FLUSH_EVERY: u32 = 10;

/// I/O buffer of the file writer: large sequential writes, about one raw frame (the buffer is
/// one largest message if that is more). It is also what a killed process can lose of an
/// open chunk beyond the frames in complete chunks.
pub const FILE_BUFFER: usize = 2 << 20;

/// Linux `errno` values of a full disk (ENOSPC), an exceeded quota (EDQUOT) and an exceeded
/// file-size limit (EFBIG, `ulimit -f` with SIGXFSZ ignored): std names only some of them.
const ENOSPC: i32 = 28;
const EDQUOT: i32 = 122;
const EFBIG: i32 = 27;

/// When closed chunks are forced from the OS's cache to the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SyncPolicy {
    /// Never `fsync` while recording (only [`ClipWriter::sync`] and the end of a
    /// [`ClipWriter::finish`] with another policy do): survives a killed process, not a power
    /// loss. The fastest; the default.
    Never,
    /// `fsync` (data only) after every chunk: a power loss loses at most one chunk.
    EveryChunk,
    /// `fsync` after a chunk closes if the last sync is at least this old: a power loss loses
    /// at most this long plus one chunk. Bounds the sync rate on slow media (SD cards).
    AtMostEvery(Duration),
}

/// When the writer closes a chunk (hands it to the OS) and syncs it to the disk: the flush
/// interval, and with it the data-loss bound of the module docs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlushPolicy {
    /// Close the chunk every this many raw frames (0 = not by count). Mirrors
    /// [`RecordingOptions::flush_every_frames`].
    pub every_frames: u32,
    /// Close the chunk once its first message is this old (wall clock), checked on every write
    /// and by [`ClipWriter::poll`] (call it when frames stop coming). `None`: not by time.
    pub every: Option<Duration>,
    /// When closed chunks are synced to the disk.
    pub sync: SyncPolicy,
}

impl FlushPolicy {
    /// The policy [`ClipWriter::create`] uses: close every `options.flush_every_frames` raw
    /// frames, no time limit, no fsync.
    pub fn from_options(options: &RecordingOptions) -> FlushPolicy {
        FlushPolicy {
            every_frames: options.flush_every_frames,
            every: None,
            sync: SyncPolicy::Never,
        }
    }
}

impl Default for FlushPolicy {
    fn default() -> Self {
        FlushPolicy::from_options(&RecordingOptions::default())
    }
}

/// What made a write fail (the writer is stopped and the file closed, see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WriteFailureKind {
    /// No space left on the device, or the disk quota is exceeded.
    DiskFull,
    /// The file reached the process's file-size limit (`ulimit -f`).
    FileTooLarge,
    /// Any other write error (I/O error, device removed, ...).
    WriteFailed,
}

impl WriteFailureKind {
    /// A short name for messages: `disk full`, `disk full: file size limit reached`, `write
    /// failed`.
    pub fn name(self) -> &'static str {
        match self {
            WriteFailureKind::DiskFull => "disk full",
            WriteFailureKind::FileTooLarge => "disk full: file size limit reached",
            WriteFailureKind::WriteFailed => "write failed",
        }
    }

    fn of(e: &io::Error) -> WriteFailureKind {
        match e.raw_os_error() {
            Some(ENOSPC) | Some(EDQUOT) => WriteFailureKind::DiskFull,
            Some(EFBIG) => WriteFailureKind::FileTooLarge,
            _ => WriteFailureKind::WriteFailed,
        }
    }
}

/// The end of a clip whose writing failed: a Data End record (CRC 0 = not computed), a footer
/// with no summary (offsets 0), and the end magic. 50 bytes, so it fits where the failed chunk
/// was.
fn closing_records() -> [u8; 50] {
    let mut b = [0u8; 50];
    b[0] = mcap_writer::op::DATA_END;
    b[1..9].copy_from_slice(&4u64.to_le_bytes());
    // b[9..13]: data section CRC 0.
    b[13] = mcap_writer::op::FOOTER;
    b[14..22].copy_from_slice(&20u64.to_le_bytes());
    // b[22..42]: summary start, summary offset start, summary CRC, all 0.
    b[42..50].copy_from_slice(MAGIC);
    b
}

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
/// the summary (dropping the writer finishes too, silently). When chunks are closed and synced
/// is its [`FlushPolicy`] (module docs: the data-loss bound).
pub struct ClipWriter {
    out: McapOut,
    policy: FlushPolicy,
    chunk_size: u64,
    /// Message bytes in the open chunk.
    chunk_bytes: u64,
    /// When the open chunk got its first message.
    chunk_started: Option<Instant>,
    /// File length at the end of the last complete chunk (and its message indexes).
    durable_end: u64,
    /// Raw frames in complete chunks, and in synced ones.
    durable_frames: u64,
    synced_frames: u64,
    last_sync: Instant,
    failure: Option<(WriteFailureKind, ClipError)>,
    /// The summary was written (or the writer stopped): nothing is left for `drop` to do.
    finished: bool,
    path: PathBuf,
    format: FrameFormat,
    raw_channel: u16,
    /// Longest raw message (the room `write_raw` asks the write buffer for).
    raw_capacity: usize,
    /// Channel id, size and longest message of the processed frames.
    processed_channel: Option<(u16, usize, usize, usize)>,
    telemetry_channel: Option<u16>,
    scene_channel: Option<u16>,
    text: String,
    since_flush: u32,
    frames: u64,
    message_seq: u32,
}

/// The error of a failed write: the kind and the OS's words, naming the file.
fn io_error(path: &Path, e: &io::Error) -> ClipError {
    ClipError::Io(format!(
        "{}: {} ({e})",
        path.display(),
        WriteFailureKind::of(e).name()
    ))
}

impl ClipWriter {
    /// Creates `path` for frames of `format`, closing chunks as `options` says
    /// ([`FlushPolicy::from_options`]: every `flush_every_frames` frames, no fsync).
    pub fn create(
        path: &Path,
        format: FrameFormat,
        options: &RecordingOptions,
    ) -> Result<ClipWriter, ClipError> {
        Self::create_with_policy(path, format, options, FlushPolicy::from_options(options))
    }

    /// Creates `path` for frames of `format` with an explicit flush policy (the policy's
    /// `every_frames` wins over `options.flush_every_frames`). The header, schemas, channels
    /// and metadata reach the OS before this returns, so even a clip killed before its first
    /// chunk closes opens as a clip.
    pub fn create_with_policy(
        path: &Path,
        format: FrameFormat,
        options: &RecordingOptions,
        policy: FlushPolicy,
    ) -> Result<ClipWriter, ClipError> {
        format
            .validate()
            .map_err(|e| ClipError::Format(format!("{}: {e}", path.display())))?;
        let io = |e: io::Error| io_error(path, &e);
        let file = File::create(path)
            .map_err(|e| ClipError::Io(format!("{}: cannot create: {e}", path.display())))?;
        let chunk_size = options.chunk_size.max(1);
        let raw_capacity = schema::raw_message_capacity(&format);
        let processed_capacity = options
            .processed
            .map_or(0, |(w, h)| schema::processed_message_capacity(w, h));
        // Messages of one channel in a chunk: one per raw frame, and a chunk closes after
        // `every_frames` frames or once it is past `chunk_size` bytes (one raw frame more at
        // most); one spare.
        let by_size = (chunk_size / raw_capacity as u64).saturating_add(1);
        let by_count = match policy.every_frames {
            0 => u64::MAX,
            n => u64::from(n),
        };
        let per_chunk = by_size.min(by_count).saturating_add(1) as usize;
        let mut out = McapOut::create(
            file,
            "",
            concat!("mesopic-platform/", env!("CARGO_PKG_VERSION")),
            raw_capacity.max(processed_capacity),
            per_chunk,
        )
        .map_err(io)?;
        let mut meta = BTreeMap::new();
        meta.insert("width".to_string(), format.width.to_string());
        meta.insert("height".to_string(), format.height.to_string());
        meta.insert("bit_depth".to_string(), format.bit_depth.to_string());
        meta.insert("black_level".to_string(), format.black_level.to_string());
        meta.insert("white_level".to_string(), format.white_level.to_string());
        meta.insert("cfa".to_string(), format.cfa.to_string());
        let raw_schema = out
            .add_schema(
                schema::RAW_SCHEMA_NAME,
                "ros2msg",
                schema::RAW_SCHEMA.as_bytes(),
            )
            .map_err(io)?;
        let raw_channel = out
            .add_channel(raw_schema, schema::RAW_TOPIC, "cdr", &meta)
            .map_err(io)?;
        let json_channel = |out: &mut McapOut, name: &str, body: &str, topic: &str| {
            let id = out.add_schema(name, "jsonschema", body.as_bytes())?;
            out.add_channel(id, topic, "json", &BTreeMap::new())
        };
        let processed_channel = match options.processed {
            Some((w, h)) => Some((
                json_channel(
                    &mut out,
                    schema::PROCESSED_SCHEMA_NAME,
                    schema::PROCESSED_SCHEMA,
                    schema::PROCESSED_TOPIC,
                )
                .map_err(io)?,
                w,
                h,
                processed_capacity,
            )),
            None => None,
        };
        let telemetry_channel = if options.telemetry {
            Some(
                json_channel(
                    &mut out,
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
                    &mut out,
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
            out.write_metadata(CLIP_METADATA_NAME, &options.metadata)
                .map_err(io)?;
        }
        // Schemas, channels and metadata to the OS now: a clip killed before its first chunk
        // closes still opens (with no frames).
        out.flush().map_err(io)?;
        let durable_end = out.position();
        Ok(ClipWriter {
            out,
            policy,
            chunk_size,
            chunk_bytes: 0,
            chunk_started: None,
            durable_end,
            durable_frames: 0,
            synced_frames: 0,
            last_sync: Instant::now(),
            failure: None,
            finished: false,
            path: path.to_path_buf(),
            format,
            raw_channel,
            raw_capacity,
            processed_channel,
            telemetry_channel,
            scene_channel,
            text: String::with_capacity(4096),
            since_flush: 0,
            frames: 0,
            message_seq: 0,
        })
    }

    /// Stops the writer after a failed write: classifies the error, cuts the file back to the
    /// last complete chunk and closes it there (best effort), and returns the error every
    /// later call repeats.
    fn fail(&mut self, e: io::Error) -> ClipError {
        let kind = WriteFailureKind::of(&e);
        self.finished = true;
        let kept = match close_after_failure(self.out.file(), self.durable_end) {
            Ok(()) => format!(
                "the file is closed after the last complete chunk and holds {} frames",
                self.durable_frames
            ),
            Err(s) => format!(
                "closing the file failed too ({s}); it still opens and holds at least {} frames",
                self.durable_frames
            ),
        };
        let err = ClipError::Io(format!(
            "{}: {} after {} frames ({e}); recording stopped, {kept}",
            self.path.display(),
            kind.name(),
            self.frames,
        ));
        self.failure = Some((kind, err.clone()));
        err
    }

    fn check_failed(&self) -> Result<(), ClipError> {
        match &self.failure {
            Some((_, e)) => Err(e.clone()),
            None => Ok(()),
        }
    }

    /// After a message of `len` data bytes was written (or failed to be): counts it and closes
    /// the chunk if it is full or old.
    fn written(&mut self, r: io::Result<usize>, raw: bool) -> Result<(), ClipError> {
        let len = match r {
            Ok(len) => len as u64,
            Err(e) => return Err(self.fail(e)),
        };
        self.chunk_bytes += len;
        self.chunk_started.get_or_insert_with(Instant::now);
        if raw {
            self.frames += 1;
            self.since_flush += 1;
        }
        let by_count = self.policy.every_frames > 0 && self.since_flush >= self.policy.every_frames;
        if by_count || self.chunk_bytes > self.chunk_size || self.chunk_is_old() {
            self.flush()?;
        }
        Ok(())
    }

    fn chunk_is_old(&self) -> bool {
        match (self.policy.every, self.chunk_started) {
            (Some(limit), Some(t)) => t.elapsed() >= limit,
            _ => false,
        }
    }

    /// The next message sequence number (1, 2, ...; per clip, over every channel).
    fn next_seq(&mut self) -> u32 {
        self.message_seq = self.message_seq.wrapping_add(1);
        self.message_seq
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
        self.check_failed()?;
        let seq = self.next_seq();
        let t = info.meta.timestamp_ns;
        let r = self
            .out
            .message_with(self.raw_channel, seq, t, t, self.raw_capacity, |buf| {
                schema::append_raw(frame.format(), frame.data(), info, buf)
            });
        self.written(r, true)
    }

    /// Appends one processed frame: packed 8-bit RGB of the size given in the options.
    pub fn write_processed(&mut self, rgb: &[u8], timestamp_ns: u64) -> Result<(), ClipError> {
        let Some((id, w, h, capacity)) = self.processed_channel else {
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
        self.check_failed()?;
        let seq = self.next_seq();
        let r = self
            .out
            .message_with(id, seq, timestamp_ns, timestamp_ns, capacity, |buf| {
                schema::append_processed(rgb, w, h, timestamp_ns, buf)
            });
        self.written(r, false)
    }

    /// Appends one JSON message from `self.text`.
    fn write_text(&mut self, id: u16, timestamp_ns: u64) -> Result<(), ClipError> {
        let seq = self.next_seq();
        let r = self
            .out
            .message(id, seq, timestamp_ns, timestamp_ns, self.text.as_bytes());
        self.written(r, false)
    }

    /// Appends one telemetry message.
    pub fn write_telemetry(&mut self, t: &Telemetry) -> Result<(), ClipError> {
        let Some(id) = self.telemetry_channel else {
            return Err(ClipError::Format(format!(
                "{}: the clip was created without the telemetry channel",
                self.path.display()
            )));
        };
        self.check_failed()?;
        schema::encode_telemetry(t, &mut self.text);
        self.write_text(id, t.timestamp_ns)
    }

    /// Appends one scene-truth message.
    pub fn write_scene(&mut self, s: &SceneTruth) -> Result<(), ClipError> {
        let Some(id) = self.scene_channel else {
            return Err(ClipError::Format(format!(
                "{}: the clip was created without the scene channel",
                self.path.display()
            )));
        };
        self.check_failed()?;
        schema::encode_scene(s, &mut self.text);
        self.write_text(id, s.timestamp_ns)
    }

    /// Closes the current chunk and hands the file to the OS (and syncs it if the policy says
    /// so): everything written so far survives a killed process from here on.
    pub fn flush(&mut self) -> Result<(), ClipError> {
        self.check_failed()?;
        if let Err(e) = self.out.close_chunk().and_then(|()| self.out.flush()) {
            return Err(self.fail(e));
        }
        self.since_flush = 0;
        self.chunk_bytes = 0;
        self.chunk_started = None;
        self.durable_end = self.out.position();
        self.durable_frames = self.frames;
        let sync = match self.policy.sync {
            SyncPolicy::Never => false,
            SyncPolicy::EveryChunk => true,
            SyncPolicy::AtMostEvery(d) => self.last_sync.elapsed() >= d,
        };
        if sync {
            self.sync_now()?;
        }
        Ok(())
    }

    fn sync_now(&mut self) -> Result<(), ClipError> {
        if let Err(e) = self.out.file().sync_data() {
            return Err(self.fail(e));
        }
        self.last_sync = Instant::now();
        self.synced_frames = self.durable_frames;
        Ok(())
    }

    /// Closes the current chunk and forces the file to the disk now, whatever the policy:
    /// everything written so far survives a power loss from here on.
    pub fn sync(&mut self) -> Result<(), ClipError> {
        self.flush()?;
        self.sync_now()
    }

    /// Closes the open chunk if it is older than [`FlushPolicy::every`]: call it from the
    /// recording loop when no frame came for a while (a stalled camera), so that the time
    /// bound holds without new frames. Cheap when there is nothing to do.
    pub fn poll(&mut self) -> Result<(), ClipError> {
        if self.chunk_is_old() {
            self.flush()?;
        }
        Ok(())
    }

    /// The flush policy in force.
    pub fn flush_policy(&self) -> FlushPolicy {
        self.policy
    }

    /// Changes the flush policy from the next write on.
    pub fn set_flush_policy(&mut self, policy: FlushPolicy) {
        self.policy = policy;
    }

    /// Raw frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Raw frames in closed chunks: a reader recovers at least these after the process is
    /// killed.
    pub fn durable_frames(&self) -> u64 {
        self.durable_frames
    }

    /// Raw frames in chunks synced to the disk: these survive a power loss.
    pub fn synced_frames(&self) -> u64 {
        self.synced_frames
    }

    /// Why the writer stopped, if a write failed (disk full, file-size limit, I/O error).
    pub fn failure(&self) -> Option<WriteFailureKind> {
        self.failure.as_ref().map(|(k, _)| *k)
    }

    /// Writes the summary, footer and end magic, and flushes (and syncs unless the policy is
    /// [`SyncPolicy::Never`]). Returns the raw frame count. After a failed write it returns
    /// that failure (the file was already closed after the last complete chunk).
    pub fn finish(mut self) -> Result<u64, ClipError> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<u64, ClipError> {
        self.flush()?;
        self.finished = true;
        let sync = self.policy.sync != SyncPolicy::Never;
        let done = self.out.finish().and_then(|()| {
            if sync {
                self.out.file().sync_all()
            } else {
                Ok(())
            }
        });
        match done {
            Ok(()) => Ok(self.frames),
            Err(e) => {
                let kept = match close_after_failure(self.out.file(), self.durable_end) {
                    Ok(()) => format!(
                        "the file is closed and holds all {} frames",
                        self.durable_frames
                    ),
                    Err(s) => format!("closing the file failed too ({s})"),
                };
                let kind = WriteFailureKind::of(&e);
                let err = ClipError::Io(format!(
                    "{}: {} while writing the summary ({e}); {kept}",
                    self.path.display(),
                    kind.name()
                ));
                self.failure = Some((kind, err.clone()));
                Err(err)
            }
        }
    }
}

/// Dropping an unfinished writer finishes the clip (summary, footer), ignoring errors.
impl Drop for ClipWriter {
    fn drop(&mut self) {
        if !self.finished && self.failure.is_none() {
            let _ = self.finish_inner();
        }
    }
}

/// Cuts `file` back to `end` (the end of the last complete chunk) and closes the clip there
/// with [`closing_records`], synced.
fn close_after_failure(file: &File, end: u64) -> io::Result<()> {
    use std::os::unix::fs::FileExt;
    file.set_len(end)?;
    file.write_all_at(&closing_records(), end)?;
    file.sync_all()
}
