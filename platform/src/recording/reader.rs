//! The clip reader: linear, streaming (memory is one record, about one raw frame), tolerant of a
//! truncated or damaged tail (every whole frame before it is delivered, then the reader stops and
//! says why), and counting messages per channel, sequence gaps and distinct exposures as it goes.
//!
//! A recording whose writer died ends in a chunk that was never closed: the MCAP writer writes
//! a placeholder chunk header (lengths all ones) and fills it in when the chunk closes. The
//! `mcap` crate's reader stops at such a header. This reader then checks that the unfinished
//! chunk follows exactly the messages it has read (the message indexes of the complete chunks
//! count them) and salvages the chunk's records one by one, up to the first record that is cut
//! or does not parse. Salvaged frames have no CRC (the chunk's was never written); after a kill
//! their bytes are what the writer wrote, after a power loss they may not be (sync the clip).
//!
//! ```no_run
//! # use mesopic_platform::recording::ClipReader;
//! # use mesopic_platform::RawFrameBuf;
//! let mut clip = ClipReader::open("clip.mcap".as_ref())?;
//! let mut buf = RawFrameBuf::new(clip.format());
//! while let Some(info) = clip.next_raw(&mut buf)? {
//!     // buf holds the frame, info its metadata (timestamp, exposure, bracket position).
//! #   let _ = info;
//! }
//! if let Some(why) = &clip.report().truncated {
//!     eprintln!("truncated ({why}); recovered {} frames", clip.report().frames);
//! }
//! # Ok::<(), mesopic_platform::recording::ClipError>(())
//! ```

use super::schema::{self, RAW_TOPIC};
use super::writer::CLIP_METADATA_NAME;
use super::ClipError;
use crate::source::{
    ErrorKind, ErrorType, FrameFormat, FrameInfo, FrameSource, RawFrameBuf, SourceError,
    StreamStats,
};
use mcap::records::op;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::McapError;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Smallest read from the file: large sequential reads (a raw frame is about 2 MB).
const READ_SIZE: usize = 1 << 20;

/// Largest read from the file at once: a record that claims more is read in pieces of this,
/// so a damaged length costs memory only up to what the file really holds.
const MAX_READ: usize = 8 << 20;

/// Longest record the reader accepts (a 16-bit frame of 16k x 16k samples); a longer length
/// is damage, reported as such instead of being allocated.
const MAX_RECORD: usize = 1 << 29;

/// Gaps listed individually in a report; more are only counted (a clip with thousands of gaps is
/// broken in a way a list does not help with).
const MAX_GAPS_LISTED: usize = 64;

/// Distinct exposure times (and gains) listed; an auto-exposure clip uses a few dozen.
const MAX_DISTINCT: usize = 256;

/// Bytes before the message data in an MCAP Message record: channel id (2), sequence (4), log
/// time (8), publish time (8).
const MESSAGE_HEADER_LEN: usize = 22;

/// An MCAP record's opcode (1) and length (8).
const OPCODE_LEN: u64 = 9;

/// Bytes of an uncompressed chunk's header: start and end time (8 + 8), uncompressed size (8),
/// CRC (4), compression string length (4) and an empty string, compressed size (8).
const CHUNK_HEADER_LEN: u64 = 40;

/// The placeholder the MCAP writer puts in an open chunk's length fields.
const PLACEHOLDER: u64 = u64::MAX;

/// Largest record salvaged from an unfinished chunk: [`MAX_RECORD`] (a larger length is
/// damage, not a frame, and must not become an allocation).
const MAX_SALVAGE_RECORD: u64 = MAX_RECORD as u64;

/// A gap in the raw frames' sequence numbers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Gap {
    /// The sequence number before the gap.
    pub after: u64,
    /// How many sequence numbers are missing.
    pub missing: u64,
}

/// What a reader has seen so far (complete once it returned `None`).
#[derive(Debug, Clone, PartialEq)]
pub struct ClipReport {
    /// The file.
    pub path: PathBuf,
    /// Whole raw frames read.
    pub frames: u64,
    /// Frame format (of the first raw frame, or the raw channel's metadata).
    pub format: FrameFormat,
    /// Messages per topic (every channel, including ones with no message).
    pub channels: BTreeMap<String, u64>,
    /// Sequence number of the first and last raw frame.
    pub sequence_range: Option<(u64, u64)>,
    /// Sensor timestamp of the first and last raw frame, ns.
    pub timestamp_range: Option<(u64, u64)>,
    /// Frames missing according to the sequence numbers.
    pub dropped: u64,
    /// The gaps (the first [`MAX_GAPS_LISTED`]).
    pub gaps: Vec<Gap>,
    /// Raw frames whose sequence number did not increase.
    pub out_of_order: u64,
    /// Distinct exposure times, seconds, sorted.
    pub exposures_s: Vec<f64>,
    /// Distinct analogue gains, sorted.
    pub gains: Vec<f64>,
    /// Longest bracket cycle seen.
    pub bracket_count: u8,
    /// Raw messages that could not be decoded (skipped), and the first reason.
    pub bad_frames: u64,
    /// Why the first bad raw message was skipped.
    pub first_bad: Option<String>,
    /// Why reading stopped early: the file is truncated or damaged after the last whole frame.
    pub truncated: Option<String>,
    /// The `mesopic.clip` metadata (scenario, seed, ...), if the clip has it.
    pub metadata: BTreeMap<String, String>,
}

impl ClipReport {
    /// Duration covered by the raw frames, seconds: the span of their timestamps plus one mean
    /// frame interval (so 10 frames at 10 fps last 1 s).
    pub fn duration_s(&self) -> f64 {
        match self.timestamp_range {
            Some((a, b)) if self.frames > 1 && b > a => {
                let span = (b - a) as f64 * 1e-9;
                span * self.frames as f64 / (self.frames - 1) as f64
            }
            _ => 0.0,
        }
    }

    fn insert_distinct(list: &mut Vec<f64>, v: f64) {
        match list.binary_search_by(|x| x.total_cmp(&v)) {
            Ok(_) => {}
            Err(i) if list.len() < MAX_DISTINCT => list.insert(i, v),
            Err(_) => {}
        }
    }

    fn count_frame(&mut self, info: &FrameInfo) {
        let m = &info.meta;
        if let Some((_, last)) = self.sequence_range {
            if m.sequence <= last {
                self.out_of_order += 1;
            } else if m.sequence > last + 1 {
                let missing = m.sequence - last - 1;
                self.dropped += missing;
                if self.gaps.len() < MAX_GAPS_LISTED {
                    self.gaps.push(Gap {
                        after: last,
                        missing,
                    });
                }
            }
        }
        self.sequence_range = Some(match self.sequence_range {
            None => (m.sequence, m.sequence),
            Some((a, b)) => (a.min(m.sequence), b.max(m.sequence)),
        });
        self.timestamp_range = Some(match self.timestamp_range {
            None => (m.timestamp_ns, m.timestamp_ns),
            Some((a, b)) => (a.min(m.timestamp_ns), b.max(m.timestamp_ns)),
        });
        Self::insert_distinct(&mut self.exposures_s, m.exposure_s);
        Self::insert_distinct(&mut self.gains, m.analogue_gain);
        self.bracket_count = self.bracket_count.max(info.bracket_count);
        self.frames += 1;
    }
}

/// Reads a clip's raw frames in file order.
pub struct ClipReader {
    path: PathBuf,
    file: File,
    lin: LinearReader,
    eof: bool,
    raw_channel: Option<u16>,
    /// Channel id -> (topic, messages).
    channels: BTreeMap<u16, (String, u64)>,
    /// The first raw message, read by `open` to learn the format; delivered first.
    pending: Option<Vec<u8>>,
    done: bool,
    report: ClipReport,
    stats: StreamStats,
    cfa_cache: schema::CfaCache,
    /// Message records seen, on any channel (checked against the message indexes before
    /// salvaging an unfinished chunk).
    messages_seen: u64,
    /// Where salvaging an unfinished chunk has got to: (next record offset, file length).
    salvage: Option<(u64, u64)>,
    /// Raw frames recovered by salvage.
    salvaged: u64,
    /// The salvaged record being handled (grown once to a frame's size).
    salvage_buf: Vec<u8>,
}

/// Pulls the next record out of the linear reader, reading the file as it asks, and hands it
/// to `f` (a closure, so that the record's borrow of the reader ends before the next read).
fn with_next_record<R>(
    lin: &mut LinearReader,
    file: &mut File,
    eof: &mut bool,
    f: impl FnOnce(u8, &[u8]) -> R,
) -> Result<Option<R>, McapError> {
    loop {
        let need = match lin.next_event() {
            None => return Ok(None),
            Some(Err(e)) => return Err(e),
            Some(Ok(LinearReadEvent::Record { opcode, data })) => return Ok(Some(f(opcode, data))),
            Some(Ok(LinearReadEvent::ReadRequest(n))) => n,
        };
        if *eof {
            lin.notify_read(0);
            continue;
        }
        let slot = lin.insert(need.clamp(READ_SIZE, MAX_READ));
        let got = loop {
            match file.read(slot) {
                Ok(n) => break n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(McapError::Io(e)),
            }
        };
        if got == 0 {
            *eof = true;
        }
        lin.notify_read(got);
    }
}

/// What one record meant to the reader.
enum Step {
    Continue,
    Raw,
    RawChannel(Option<FrameFormat>),
}

impl ClipReader {
    /// Opens a clip and reads up to its first raw frame (to learn the format).
    pub fn open(path: &Path) -> Result<ClipReader, ClipError> {
        let mut file = File::open(path)
            .map_err(|e| ClipError::NotFound(format!("{}: cannot open: {e}", path.display())))?;
        let mut magic = [0u8; 8];
        let mut n = 0;
        while n < magic.len() {
            match file.read(&mut magic[n..]) {
                Ok(0) => break,
                Ok(k) => n += k,
                Err(e) => return Err(ClipError::Io(format!("{}: {e}", path.display()))),
            }
        }
        if n == 0 {
            return Err(ClipError::NotMcap(format!(
                "{}: empty file (0 bytes), not an MCAP clip",
                path.display()
            )));
        }
        if n < magic.len() || magic != mcap::MAGIC {
            return Err(ClipError::NotMcap(format!(
                "{}: not an MCAP file (it does not start with the MCAP magic bytes)",
                path.display()
            )));
        }
        let lin = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_start_magic(true)
                .with_validate_chunk_crcs(true)
                .with_record_length_limit(MAX_RECORD),
        );
        let mut reader = ClipReader {
            path: path.to_path_buf(),
            file,
            lin,
            eof: false,
            raw_channel: None,
            channels: BTreeMap::new(),
            pending: None,
            done: false,
            report: ClipReport {
                path: path.to_path_buf(),
                frames: 0,
                format: FrameFormat {
                    width: 0,
                    height: 0,
                    bit_depth: 0,
                    black_level: 0,
                    white_level: 0,
                    cfa: Default::default(),
                },
                channels: BTreeMap::new(),
                sequence_range: None,
                timestamp_range: None,
                dropped: 0,
                gaps: Vec::new(),
                out_of_order: 0,
                exposures_s: Vec::new(),
                gains: Vec::new(),
                bracket_count: 0,
                bad_frames: 0,
                first_bad: None,
                truncated: None,
                metadata: BTreeMap::new(),
            },
            stats: StreamStats::default(),
            cfa_cache: schema::CfaCache::default(),
            messages_seen: 0,
            salvage: None,
            salvaged: 0,
            salvage_buf: Vec::new(),
        };
        let mut format_from_meta = None;
        loop {
            match reader.pump()? {
                Pumped::Raw(bytes) => match schema::decode_raw_header(&bytes) {
                    Ok(h) => {
                        reader.report.format = h.format;
                        reader.pending = Some(bytes);
                        break;
                    }
                    Err(e) => reader.note_bad(e.0),
                },
                Pumped::RawChannel(meta) => format_from_meta = meta,
                Pumped::End => {
                    if reader.raw_channel.is_none() {
                        let topics: Vec<&str> =
                            reader.channels.values().map(|(t, _)| t.as_str()).collect();
                        let mut why = format!(
                            "{}: no {RAW_TOPIC} channel (raw frames); channels found: {}",
                            path.display(),
                            if topics.is_empty() {
                                "none".to_string()
                            } else {
                                topics.join(", ")
                            }
                        );
                        if let Some(t) = &reader.report.truncated {
                            why += &format!(" (the file is cut short: {t})");
                        }
                        return Err(ClipError::NoRawChannel(why));
                    }
                    match format_from_meta {
                        Some(f) => reader.report.format = f,
                        None => {
                            return Err(ClipError::NoRawChannel(format!(
                                "{}: the {RAW_TOPIC} channel has no frame",
                                path.display()
                            )))
                        }
                    }
                    break;
                }
            }
        }
        Ok(reader)
    }

    fn note_bad(&mut self, why: String) {
        self.report.bad_frames += 1;
        if self.report.first_bad.is_none() {
            self.report.first_bad = Some(why);
        }
    }

    /// The format of the clip's frames: make the caller's [`RawFrameBuf`] from it.
    pub fn format(&self) -> FrameFormat {
        self.report.format
    }

    /// What has been read so far; complete once [`ClipReader::next_raw`] returned `None`.
    pub fn report(&self) -> &ClipReport {
        &self.report
    }

    /// The `mesopic.clip` metadata seen so far (written at the start by mesopic's writer).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.report.metadata
    }

    /// Reads records until the next raw frame, the end, or a stop. Only `open` asks for the raw
    /// message bytes as a vector (once); afterwards frames are decoded in place by `advance`.
    fn pump(&mut self) -> Result<Pumped, ClipError> {
        let mut out = None;
        let got = self.advance(&mut |bytes| {
            out = Some(bytes.to_vec());
        })?;
        Ok(match (got, out) {
            (Advanced::Raw, Some(bytes)) => Pumped::Raw(bytes),
            (Advanced::RawChannel(m), _) => Pumped::RawChannel(m),
            _ => Pumped::End,
        })
    }

    /// The core loop: handles records until a raw message (handed to `on_raw`), the raw
    /// channel record, or the end of what can be read.
    fn advance(&mut self, on_raw: &mut dyn FnMut(&[u8])) -> Result<Advanced, ClipError> {
        if self.done {
            return Ok(Advanced::End);
        }
        loop {
            if self.salvage.is_some() {
                match self.salvage_next(on_raw) {
                    Some(Step::Continue) => continue,
                    Some(Step::Raw) => {
                        self.salvaged += 1;
                        return Ok(Advanced::Raw);
                    }
                    Some(Step::RawChannel(f)) => return Ok(Advanced::RawChannel(f)),
                    None => {
                        self.done = true;
                        return Ok(Advanced::End);
                    }
                }
            }
            let channels = &mut self.channels;
            let raw_channel = &mut self.raw_channel;
            let metadata = &mut self.report.metadata;
            let seen = &mut self.messages_seen;
            let rec = with_next_record(
                &mut self.lin,
                &mut self.file,
                &mut self.eof,
                |opcode, data| {
                    handle_record(opcode, data, channels, raw_channel, metadata, seen, on_raw)
                },
            );
            let step = match rec {
                Ok(Some(step)) => step,
                Ok(None) => {
                    self.done = true;
                    return Ok(Advanced::End);
                }
                Err(McapError::UnsupportedCompression(c)) => {
                    self.done = true;
                    return Err(ClipError::Format(format!(
                        "{}: chunks are compressed with {c}; this build reads uncompressed \
                         chunks only (build mesopic-platform with the `compression` feature)",
                        self.path.display()
                    )));
                }
                Err(e) => {
                    let cut = matches!(e, McapError::UnexpectedEof | McapError::UnexpectedEoc);
                    if cut {
                        if let Some(start) = self.find_unfinished_chunk() {
                            self.salvage = Some(start);
                            continue;
                        }
                    }
                    self.done = true;
                    self.report.truncated = Some(match e {
                        McapError::UnexpectedEof => {
                            "the file ends in the middle of a record".to_string()
                        }
                        other => other.to_string(),
                    });
                    return Ok(Advanced::End);
                }
            };
            match step {
                Step::Continue => {}
                Step::Raw => return Ok(Advanced::Raw),
                Step::RawChannel(f) => return Ok(Advanced::RawChannel(f)),
            }
        }
    }

    /// Reads `buf.len()` bytes at `at`; false if the file ends first or reading fails.
    fn read_at(file: &mut File, at: u64, buf: &mut [u8]) -> bool {
        file.seek(SeekFrom::Start(at)).is_ok() && file.read_exact(buf).is_ok()
    }

    /// After the linear reader stopped at a cut: walks the top-level records from the start
    /// (lengths only) to the first one that is not complete. If that is an uncompressed chunk
    /// with the writer's placeholder header, and the message indexes of the chunks before it
    /// count exactly the messages read so far, returns where its records start and the file
    /// length.
    fn find_unfinished_chunk(&mut self) -> Option<(u64, u64)> {
        let file_len = self.file.metadata().ok()?.len();
        let mut pos = mcap::MAGIC.len() as u64;
        let mut indexed = 0u64;
        let mut head = [0u8; OPCODE_LEN as usize];
        loop {
            if !Self::read_at(&mut self.file, pos, &mut head) {
                return None;
            }
            let opcode = head[0];
            let len = u64::from_le_bytes(head[1..9].try_into().ok()?);
            let body = pos + OPCODE_LEN;
            match opcode {
                op::CHUNK => {
                    let mut h = [0u8; CHUNK_HEADER_LEN as usize];
                    if !Self::read_at(&mut self.file, body, &mut h) {
                        return None;
                    }
                    let compression_len = u32::from_le_bytes(h[28..32].try_into().ok()?);
                    let compressed = u64::from_le_bytes(h[32..40].try_into().ok()?);
                    let unfinished = len == PLACEHOLDER || compressed == PLACEHOLDER;
                    if unfinished {
                        let ok = compression_len == 0 && indexed == self.messages_seen;
                        return ok.then_some((body + CHUNK_HEADER_LEN, file_len));
                    }
                }
                op::MESSAGE_INDEX => {
                    // channel id (2), then the entries' byte length (4), 16 bytes an entry.
                    indexed += len.saturating_sub(6) / 16;
                }
                op::DATA_END | op::FOOTER => return None,
                _ => {}
            }
            match body.checked_add(len) {
                Some(next) if next <= file_len => pos = next,
                _ => return None,
            }
        }
    }

    /// The next record of an unfinished chunk being salvaged, handled like any other; `None`
    /// (and the report says why) where the chunk's records stop.
    fn salvage_next(&mut self, on_raw: &mut dyn FnMut(&[u8])) -> Option<Step> {
        let (pos, end) = self.salvage?;
        let mut head = [0u8; OPCODE_LEN as usize];
        let stop = |r: &mut ClipReader, why: &str| {
            r.salvage = None;
            r.report.truncated = Some(format!(
                "the recording was not finished (its writer was killed or lost power): its \
                 last chunk was never closed; {} frames recovered from that chunk without a \
                 CRC check, {why}",
                r.salvaged
            ));
            None
        };
        if pos + OPCODE_LEN > end || !Self::read_at(&mut self.file, pos, &mut head) {
            return stop(self, "up to the end of the file");
        }
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().ok()?);
        if !matches!(opcode, op::SCHEMA | op::CHANNEL | op::MESSAGE) || len > MAX_SALVAGE_RECORD {
            return stop(self, "up to bytes that are not a record");
        }
        if len > end - pos - OPCODE_LEN {
            return stop(self, "up to a record the file ends in the middle of");
        }
        let mut buf = std::mem::take(&mut self.salvage_buf);
        buf.resize(len as usize, 0);
        if !Self::read_at(&mut self.file, pos + OPCODE_LEN, &mut buf) {
            self.salvage_buf = buf;
            return stop(self, "up to a read error");
        }
        self.salvage = Some((pos + OPCODE_LEN + len, end));
        let step = handle_record(
            opcode,
            &buf,
            &mut self.channels,
            &mut self.raw_channel,
            &mut self.report.metadata,
            &mut self.messages_seen,
            on_raw,
        );
        self.salvage_buf = buf;
        Some(step)
    }

    /// Raw frames recovered from an unfinished chunk (a recording whose writer was killed).
    pub fn salvaged_frames(&self) -> u64 {
        self.salvaged
    }

    fn finish_frame(&mut self, info: &FrameInfo) {
        self.report.count_frame(info);
        self.stats.count_frame(info.meta.sequence);
        self.sync_channels();
    }

    fn sync_channels(&mut self) {
        for (topic, n) in self.channels.values() {
            if let Some(v) = self.report.channels.get_mut(topic) {
                *v = *n;
            } else {
                self.report.channels.insert(topic.clone(), *n);
            }
        }
    }

    /// Reads the next raw frame into `buf` (made from [`ClipReader::format`]). `Ok(None)` at the
    /// end of the clip, or where a truncated or damaged file stops (see
    /// [`ClipReport::truncated`]). Undecodable raw messages are skipped and counted. A frame of
    /// another size than `buf` is an error.
    pub fn next_raw(&mut self, buf: &mut RawFrameBuf) -> Result<Option<FrameInfo>, ClipError> {
        self.next_inner(Some(buf))
    }

    /// Like [`ClipReader::next_raw`] without copying the samples (for `inspect`).
    pub fn next_header(&mut self) -> Result<Option<FrameInfo>, ClipError> {
        self.next_inner(None)
    }

    fn next_inner(
        &mut self,
        mut buf: Option<&mut RawFrameBuf>,
    ) -> Result<Option<FrameInfo>, ClipError> {
        if let Some(bytes) = self.pending.take() {
            let r = self.deliver(&bytes, buf.as_deref_mut());
            self.pending = None;
            match r {
                Ok(info) => return Ok(Some(info)),
                Err(Deliver::Bad(why)) => self.note_bad(why),
                Err(Deliver::Fatal(e)) => {
                    return Err(ClipError::Format(format!("{}: {e}", self.path.display())))
                }
            }
        }
        loop {
            let mut result = None;
            let mut cache = std::mem::take(&mut self.cfa_cache);
            let mut decode = |bytes: &[u8]| {
                result = Some(decode_into(bytes, buf.as_deref_mut(), &mut cache));
            };
            let advanced = self.advance(&mut decode);
            self.cfa_cache = cache;
            match advanced? {
                Advanced::Raw => match result.expect("on_raw ran") {
                    Ok(info) => {
                        self.finish_frame(&info);
                        return Ok(Some(info));
                    }
                    Err(Deliver::Bad(why)) => self.note_bad(why),
                    Err(Deliver::Fatal(e)) => {
                        return Err(ClipError::Format(format!("{}: {e}", self.path.display())))
                    }
                },
                Advanced::RawChannel(_) => {}
                Advanced::End => {
                    self.sync_channels();
                    return Ok(None);
                }
            }
        }
    }

    fn deliver(
        &mut self,
        bytes: &[u8],
        buf: Option<&mut RawFrameBuf>,
    ) -> Result<FrameInfo, Deliver> {
        let mut cache = std::mem::take(&mut self.cfa_cache);
        let info = decode_into(bytes, buf, &mut cache);
        self.cfa_cache = cache;
        let info = info?;
        self.finish_frame(&info);
        Ok(info)
    }
}

/// Why a raw message was not delivered: skip it (`Bad`) or stop (`Fatal`, e.g. a frame that
/// does not fit the caller's buffer).
enum Deliver {
    Bad(String),
    Fatal(SourceError),
}

fn decode_into(
    bytes: &[u8],
    buf: Option<&mut RawFrameBuf>,
    cache: &mut schema::CfaCache,
) -> Result<FrameInfo, Deliver> {
    let h = schema::decode_raw_header_cached(bytes, cache).map_err(|e| Deliver::Bad(e.0))?;
    if let Some(buf) = buf {
        buf.set_frame_fields(h.format, h.info.bracket_index)
            .map_err(Deliver::Fatal)?;
        schema::decode_raw_samples(bytes, buf.data_mut());
    }
    Ok(h.info)
}

/// Handles one record: counts messages, registers channels, keeps the clip metadata, and hands
/// raw frames to `on_raw`.
fn handle_record(
    opcode: u8,
    data: &[u8],
    channels: &mut BTreeMap<u16, (String, u64)>,
    raw_channel: &mut Option<u16>,
    metadata: &mut BTreeMap<String, String>,
    messages_seen: &mut u64,
    on_raw: &mut dyn FnMut(&[u8]),
) -> Step {
    match opcode {
        op::MESSAGE => {
            *messages_seen += 1;
            if data.len() < MESSAGE_HEADER_LEN {
                return Step::Continue;
            }
            let channel = u16::from_le_bytes([data[0], data[1]]);
            if let Some((_, n)) = channels.get_mut(&channel) {
                *n += 1;
            }
            if Some(channel) == *raw_channel {
                on_raw(&data[MESSAGE_HEADER_LEN..]);
                return Step::Raw;
            }
        }
        op::CHANNEL => {
            let Some(ch) = parse_channel(data) else {
                return Step::Continue;
            };
            // The summary section repeats channels: count each id once.
            if channels.contains_key(&ch.id) {
                return Step::Continue;
            }
            channels.insert(ch.id, (ch.topic.clone(), 0));
            if ch.topic == RAW_TOPIC && raw_channel.is_none() {
                *raw_channel = Some(ch.id);
                return Step::RawChannel(format_from_metadata(&ch.metadata));
            }
        }
        op::METADATA => {
            let mut b = Fields(data);
            if let (Some(name), Some(map)) = (b.string(), b.map()) {
                if name == CLIP_METADATA_NAME {
                    *metadata = map;
                }
            }
        }
        _ => {}
    }
    Step::Continue
}

/// The fields of a Channel record the reader uses.
struct ChannelRecord {
    id: u16,
    topic: String,
    metadata: BTreeMap<String, String>,
}

/// Reads the little-endian fields of a record, every length checked against the bytes left.
/// (The `mcap` crate's own parser reserves a string's declared length before reading it, so a
/// damaged length in a small record can ask for gigabytes: found by the clip_reader fuzz
/// target.)
struct Fields<'a>(&'a [u8]);

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if n > self.0.len() {
            return None;
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Some(head)
    }

    fn u16(&mut self) -> Option<u16> {
        Some(u16::from_le_bytes(self.take(2)?.try_into().ok()?))
    }

    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }

    fn string(&mut self) -> Option<String> {
        let n = self.u32()? as usize;
        String::from_utf8(self.take(n)?.to_vec()).ok()
    }

    /// A string-to-string map: its byte length, then key and value strings.
    fn map(&mut self) -> Option<BTreeMap<String, String>> {
        let n = self.u32()? as usize;
        let mut inner = Fields(self.take(n)?);
        let mut m = BTreeMap::new();
        while !inner.0.is_empty() {
            let k = inner.string()?;
            let v = inner.string()?;
            m.insert(k, v);
        }
        Some(m)
    }
}

/// Parses a Channel record: id, schema id, topic, message encoding, metadata.
fn parse_channel(data: &[u8]) -> Option<ChannelRecord> {
    let mut b = Fields(data);
    let id = b.u16()?;
    let _schema_id = b.u16()?;
    let topic = b.string()?;
    let _encoding = b.string()?;
    let metadata = b.map()?;
    Some(ChannelRecord {
        id,
        topic,
        metadata,
    })
}

enum Pumped {
    Raw(Vec<u8>),
    RawChannel(Option<FrameFormat>),
    End,
}

enum Advanced {
    Raw,
    RawChannel(Option<FrameFormat>),
    End,
}

/// The frame format stored in the raw channel's metadata by mesopic's writer.
fn format_from_metadata(m: &BTreeMap<String, String>) -> Option<FrameFormat> {
    let num = |k: &str| m.get(k)?.parse::<u64>().ok();
    let f = FrameFormat {
        width: num("width")? as usize,
        height: num("height")? as usize,
        bit_depth: u8::try_from(num("bit_depth")?).ok()?,
        black_level: u16::try_from(num("black_level")?).ok()?,
        white_level: u16::try_from(num("white_level")?).ok()?,
        cfa: mesopic_pipeline::CfaTile::parse(m.get("cfa")?).ok()?,
    };
    f.validate().ok().map(|_| f)
}

/// Reads a whole clip without decoding pixels and returns its report (what `mesopic inspect`
/// prints).
pub fn inspect(path: &Path) -> Result<ClipReport, ClipError> {
    let mut r = ClipReader::open(path)?;
    while r.next_header()?.is_some() {}
    Ok(r.report.clone())
}

impl ErrorType for ClipReader {
    type Error = SourceError;
}

/// A recording replays through the same trait as a camera: exposure and gain are what was
/// recorded, so setting them is [`ErrorKind::Unsupported`].
impl FrameSource for ClipReader {
    fn format(&self) -> FrameFormat {
        self.report.format
    }

    fn next_frame(&mut self, buf: &mut RawFrameBuf) -> Result<FrameInfo, SourceError> {
        match self.next_raw(buf) {
            Ok(Some(info)) => Ok(info),
            Ok(None) => Err(SourceError::new(
                ErrorKind::EndOfStream,
                match &self.report.truncated {
                    Some(why) => format!(
                        "{}: truncated ({why}) after {} whole frames",
                        self.path.display(),
                        self.report.frames
                    ),
                    None => format!("{}: end of clip", self.path.display()),
                },
            )),
            Err(e) => Err(SourceError::new(ErrorKind::Other, e.to_string())),
        }
    }

    fn set_exposure(&mut self, _exposure_s: f64) -> Result<(), SourceError> {
        Err(SourceError::new(
            ErrorKind::Unsupported,
            "a recorded clip has the exposures it was recorded with",
        ))
    }

    fn set_gain(&mut self, _gain: f64) -> Result<(), SourceError> {
        Err(SourceError::new(
            ErrorKind::Unsupported,
            "a recorded clip has the gains it was recorded with",
        ))
    }

    fn set_bracket(&mut self, _s: &crate::source::BracketSchedule) -> Result<(), SourceError> {
        Err(SourceError::new(
            ErrorKind::Unsupported,
            "a recorded clip has the bracket it was recorded with",
        ))
    }

    fn stats(&self) -> StreamStats {
        self.stats
    }
}
