//! Our own MCAP writer (the record layouts of the MCAP spec, as the `mcap` crate reads them),
//! made for a recorder that must not allocate per frame. [`super::ClipWriter`] drives it; reading
//! stays on the `mcap` crate.
//!
//! What it writes: the magic, a Header, the Schema and Channel records and a Metadata record at
//! the top level of the data section, then uncompressed Chunks of Message records, each chunk
//! followed by one Message Index record per channel it holds, then Data End, the summary section
//! (the Schemas and Channels again, Statistics, Chunk Indexes, Metadata Index, Summary
//! Offsets), the Footer and the end magic. Chunk records carry the CRC-32 of their records; Data
//! End the CRC-32 of the whole data section; the Footer the CRC-32 of the summary section (all
//! checked by the `mcap` crate's and the Python reader; `platform/tests/writer_compat.rs`).
//!
//! A chunk is streamed to the file as it grows, through one buffer: it starts with a
//! placeholder header (lengths all ones, as the `mcap` crate writes it) that
//! [`McapOut::close_chunk`] overwrites with the real one, so a process killed with the chunk
//! open leaves every message that left the buffer on disk behind a placeholder the clip reader
//! recognises and salvages. (Holding a whole chunk in memory instead would lose the open
//! chunk's frames on a kill, and cost `chunk_size` of memory.)
//!
//! Memory, all reserved in [`McapOut::create`] (so the steady recording loop allocates nothing):
//!
//! - the write buffer: [`super::writer::FILE_BUFFER`] bytes, or one largest message with its
//!   record header and a chunk header if that is more (a raw or processed frame is encoded
//!   straight into it, so its bytes are copied once before the kernel copies them);
//! - per channel, the open chunk's message index entries, 16 bytes each, with room for the
//!   messages a chunk can hold by the flush policy (`every_frames`) and the chunk size; a chunk
//!   holding more grows that vector (amortised doubling, kept for the next chunks);
//! - the chunk indexes of the summary, [`CHUNK_INDEX_CAPACITY`] entries; a longer recording grows
//!   that vector by doubling (one allocation at chunk 1024, 2048, 4096, ...: never per frame);
//! - the statistics: fixed per-channel counters.

use crc32fast::Hasher;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Write};
use std::os::unix::fs::FileExt;

/// The MCAP magic bytes, at the start and the end of a file.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// The record opcodes of the MCAP spec (the same numbers as `mcap::records::op`).
pub mod op {
    /// Header: profile and library.
    pub const HEADER: u8 = 0x01;
    /// Footer: where the summary starts, its CRC.
    pub const FOOTER: u8 = 0x02;
    /// Schema: id, name, encoding, data.
    pub const SCHEMA: u8 = 0x03;
    /// Channel: id, schema id, topic, message encoding, metadata.
    pub const CHANNEL: u8 = 0x04;
    /// Message: channel id, sequence, log and publish time, data.
    pub const MESSAGE: u8 = 0x05;
    /// Chunk: a header and a run of records.
    pub const CHUNK: u8 = 0x06;
    /// Message Index: one channel's (log time, offset) entries in the chunk before it.
    pub const MESSAGE_INDEX: u8 = 0x07;
    /// Chunk Index: where a chunk and its message indexes are (summary).
    pub const CHUNK_INDEX: u8 = 0x08;
    /// Statistics: counts and the time range (summary).
    pub const STATISTICS: u8 = 0x0B;
    /// Metadata: a name and a string map.
    pub const METADATA: u8 = 0x0C;
    /// Metadata Index: where a metadata record is (summary).
    pub const METADATA_INDEX: u8 = 0x0D;
    /// Summary Offset: where a group of summary records is.
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    /// Data End: the data section's CRC.
    pub const DATA_END: u8 = 0x0F;
}

/// A record's opcode (1 byte) and length (8).
const RECORD_HEAD: usize = 9;

/// A Message record's fields before its data: channel id (2), sequence (4), log time (8),
/// publish time (8).
const MESSAGE_FIELDS: usize = 22;

/// Bytes of a Message record before its data.
pub const MESSAGE_HEAD: usize = RECORD_HEAD + MESSAGE_FIELDS;

/// An uncompressed chunk's header after its opcode and length: start and end time (8 + 8),
/// uncompressed size (8), CRC (4), an empty compression string (4), compressed size (8).
const CHUNK_HEADER: usize = 40;

/// A Message Index entry: log time and offset in the chunk's records, 8 + 8 bytes.
const INDEX_ENTRY: usize = 16;

/// Most channels a clip has: raw, processed, telemetry and scene need four; the per-chunk
/// message index offsets live in a fixed array of this many.
pub const MAX_CHANNELS: usize = 8;

/// Chunk indexes reserved at creation (184 bytes each, 184 KiB): at one chunk every 10 frames
/// at 30 fps that is 5.7 minutes of recording; longer recordings double the vector as they go
/// (one allocation at chunk 1024, 2048, 4096, ...).
pub const CHUNK_INDEX_CAPACITY: usize = 1024;

/// Most message index entries reserved per channel at creation (the per-frame messages of one
/// chunk are far fewer; this only caps a tiny-frame clip's reservation at 64 KiB a channel).
const MAX_INDEX_RESERVE: usize = 4096;

/// A string as MCAP stores it: u32 byte length, then the bytes.
fn string(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// A string-to-string map: u32 byte length, then key and value strings (key order).
fn string_map(out: &mut Vec<u8>, m: &BTreeMap<String, String>) {
    let len: usize = m.iter().map(|(k, v)| 8 + k.len() + v.len()).sum();
    out.extend_from_slice(&(len as u32).to_le_bytes());
    for (k, v) in m {
        string(out, k);
        string(out, v);
    }
}

/// A whole record (opcode, length, body) from a body built by `body`.
fn record(opcode: u8, body: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut r = vec![opcode, 0, 0, 0, 0, 0, 0, 0, 0];
    body(&mut r);
    let len = (r.len() - RECORD_HEAD) as u64;
    r[1..RECORD_HEAD].copy_from_slice(&len.to_le_bytes());
    r
}

/// Which CRC the bytes being written belong to.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Section {
    /// The data section outside chunks.
    Data,
    /// The records of the open chunk (folded into the data section's CRC when it closes).
    Chunk,
    /// The summary section (and the footer's first fields).
    Summary,
}

/// One channel: its id, its messages so far, and the open chunk's index entries.
struct ChannelState {
    id: u16,
    messages: u64,
    /// (log time, offset of the record in the chunk's records) of the open chunk's messages.
    index: Vec<[u64; 2]>,
}

/// The summary's record of one closed chunk.
#[derive(Clone, Copy)]
struct ChunkIndex {
    start_time: u64,
    end_time: u64,
    chunk_start: u64,
    chunk_length: u64,
    /// (channel id, offset of its Message Index record); the first `n_offsets` are used.
    index_offsets: [(u16, u64); MAX_CHANNELS],
    n_offsets: usize,
    index_length: u64,
    records_size: u64,
}

/// The chunk being written.
#[derive(Clone, Copy)]
struct OpenChunk {
    /// File offset of its opcode.
    start: u64,
    /// Bytes of records written into it.
    size: u64,
    /// Log time range of its messages.
    times: Option<(u64, u64)>,
}

/// An MCAP file being written (see the module docs). Every method that writes returns the I/O
/// error as it came; after one, the caller stops using it (the file is cut back and closed by
/// [`super::ClipWriter`]).
pub struct McapOut {
    file: File,
    /// Bytes not yet handed to the file; never reallocated (see [`McapOut::create`]).
    buf: Vec<u8>,
    /// Bytes handed to the file so far (the file's length while writing).
    file_pos: u64,
    section: Section,
    data_crc: Hasher,
    chunk_crc: Hasher,
    summary_crc: Hasher,
    chunk: Option<OpenChunk>,
    channels: Vec<ChannelState>,
    /// Whole Schema and Channel records, repeated in the summary.
    schema_records: Vec<Vec<u8>>,
    channel_records: Vec<Vec<u8>>,
    /// (offset, record length, name) of each Metadata record.
    metadata_index: Vec<(u64, u64, String)>,
    chunk_indexes: Vec<ChunkIndex>,
    /// Log time range of every message.
    times: Option<(u64, u64)>,
    /// Index entries reserved per channel.
    index_reserve: usize,
}

impl McapOut {
    /// Starts an MCAP file on `file` (which must be empty and positioned at its start): the
    /// magic and a Header go into the buffer. `largest_message` is the longest message data
    /// the clip will hold (the buffer has room for one, with its record header);
    /// `messages_per_chunk` how many messages of one channel a chunk holds in steady state (the
    /// index vectors are reserved for that).
    pub fn create(
        file: File,
        profile: &str,
        library: &str,
        largest_message: usize,
        messages_per_chunk: usize,
    ) -> io::Result<McapOut> {
        // Room for a chunk's placeholder header and then its largest message: a chunk that
        // opens on one never needs two writes for it.
        let capacity = super::writer::FILE_BUFFER
            .max(RECORD_HEAD + CHUNK_HEADER + MESSAGE_HEAD + largest_message);
        let mut out = McapOut {
            file,
            buf: Vec::with_capacity(capacity),
            file_pos: 0,
            section: Section::Data,
            data_crc: Hasher::new(),
            chunk_crc: Hasher::new(),
            summary_crc: Hasher::new(),
            chunk: None,
            channels: Vec::with_capacity(MAX_CHANNELS),
            schema_records: Vec::new(),
            channel_records: Vec::new(),
            metadata_index: Vec::new(),
            chunk_indexes: Vec::with_capacity(CHUNK_INDEX_CAPACITY),
            times: None,
            index_reserve: messages_per_chunk.clamp(1, MAX_INDEX_RESERVE),
        };
        out.put(MAGIC)?;
        let header = record(op::HEADER, |r| {
            string(r, profile);
            string(r, library);
        });
        out.put(&header)?;
        Ok(out)
    }

    /// The logical end of the file: bytes handed to the file plus those still buffered.
    pub fn position(&self) -> u64 {
        self.file_pos + self.buf.len() as u64
    }

    /// The file (for syncing, and for cutting it back after a failure).
    pub fn file(&self) -> &File {
        &self.file
    }

    /// Hands the buffer to the file (the OS).
    pub fn flush(&mut self) -> io::Result<()> {
        if !self.buf.is_empty() {
            (&self.file).write_all(&self.buf)?;
            self.file_pos += self.buf.len() as u64;
            self.buf.clear();
        }
        Ok(())
    }

    fn hash(&mut self, bytes: &[u8]) {
        match self.section {
            Section::Data => self.data_crc.update(bytes),
            Section::Chunk => self.chunk_crc.update(bytes),
            Section::Summary => self.summary_crc.update(bytes),
        }
    }

    /// Appends bytes (hashed into the current section's CRC), through the buffer, or straight
    /// to the file if they are more than the buffer holds.
    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.hash(bytes);
        self.put_unhashed(bytes)
    }

    fn put_unhashed(&mut self, bytes: &[u8]) -> io::Result<()> {
        if bytes.len() > self.buf.capacity() - self.buf.len() {
            self.flush()?;
        }
        if bytes.len() >= self.buf.capacity() {
            (&self.file).write_all(bytes)?;
            self.file_pos += bytes.len() as u64;
        } else {
            self.buf.extend_from_slice(bytes);
        }
        Ok(())
    }

    /// Adds a Schema record (top level, before any chunk); returns its id (1, 2, ...).
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> io::Result<u16> {
        let id = self.schema_records.len() as u16 + 1;
        let r = record(op::SCHEMA, |r| {
            r.extend_from_slice(&id.to_le_bytes());
            string(r, name);
            string(r, encoding);
            r.extend_from_slice(&(data.len() as u32).to_le_bytes());
            r.extend_from_slice(data);
        });
        self.put(&r)?;
        self.schema_records.push(r);
        Ok(id)
    }

    /// Adds a Channel record (top level, before any chunk); returns its id (1, 2, ...). At most
    /// [`MAX_CHANNELS`].
    pub fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> io::Result<u16> {
        if self.channels.len() >= MAX_CHANNELS {
            return Err(io::Error::other(format!(
                "more than {MAX_CHANNELS} channels in one clip"
            )));
        }
        let id = self.channels.len() as u16 + 1;
        let r = record(op::CHANNEL, |r| {
            r.extend_from_slice(&id.to_le_bytes());
            r.extend_from_slice(&schema_id.to_le_bytes());
            string(r, topic);
            string(r, message_encoding);
            string_map(r, metadata);
        });
        self.put(&r)?;
        self.channel_records.push(r);
        self.channels.push(ChannelState {
            id,
            messages: 0,
            index: Vec::with_capacity(self.index_reserve),
        });
        Ok(id)
    }

    /// Adds a Metadata record (top level, outside chunks: closes the open chunk first).
    pub fn write_metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> io::Result<()> {
        self.close_chunk()?;
        let r = record(op::METADATA, |r| {
            string(r, name);
            string_map(r, map);
        });
        let at = self.position();
        self.put(&r)?;
        self.metadata_index
            .push((at, r.len() as u64, name.to_string()));
        Ok(())
    }

    /// Opens a chunk if none is: its placeholder header goes out unhashed (the real one is
    /// hashed when it is known).
    fn open_chunk(&mut self) -> io::Result<()> {
        if self.chunk.is_some() {
            return Ok(());
        }
        let mut h = [0u8; RECORD_HEAD + CHUNK_HEADER];
        h[0] = op::CHUNK;
        h[1..9].copy_from_slice(&u64::MAX.to_le_bytes());
        // Start and end time 0, uncompressed size and CRC all ones, compression "" (length
        // 0), compressed size all ones: what the `mcap` crate writes, and what the clip
        // reader recognises as a chunk that was never closed.
        h[25..33].copy_from_slice(&u64::MAX.to_le_bytes());
        h[33..37].copy_from_slice(&u32::MAX.to_le_bytes());
        h[41..49].copy_from_slice(&u64::MAX.to_le_bytes());
        let start = self.position();
        self.put_unhashed(&h)?;
        self.chunk = Some(OpenChunk {
            start,
            size: 0,
            times: None,
        });
        self.section = Section::Chunk;
        self.chunk_crc.reset();
        Ok(())
    }

    fn slot(&self, channel: u16) -> io::Result<usize> {
        match self.channels.iter().position(|c| c.id == channel) {
            Some(i) => Ok(i),
            None => Err(io::Error::other(format!(
                "no channel {channel} in the clip"
            ))),
        }
    }

    /// Appends a Message record to the open chunk (opening one if needed) whose data `fill`
    /// appends to the buffer it is given (at most `max_len` bytes, so it never reallocates).
    /// Returns the data's length.
    pub fn message_with(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        max_len: usize,
        fill: impl FnOnce(&mut Vec<u8>),
    ) -> io::Result<usize> {
        let slot = self.slot(channel)?;
        self.open_chunk()?;
        if MESSAGE_HEAD + max_len > self.buf.capacity() - self.buf.len() {
            self.flush()?;
        }
        let at = self.buf.len();
        self.buf.push(op::MESSAGE);
        self.buf.extend_from_slice(&[0; 8]);
        self.buf.extend_from_slice(&channel.to_le_bytes());
        self.buf.extend_from_slice(&sequence.to_le_bytes());
        self.buf.extend_from_slice(&log_time.to_le_bytes());
        self.buf.extend_from_slice(&publish_time.to_le_bytes());
        fill(&mut self.buf);
        let len = self.buf.len() - at - MESSAGE_HEAD;
        self.buf[at + 1..at + RECORD_HEAD]
            .copy_from_slice(&((MESSAGE_FIELDS + len) as u64).to_le_bytes());
        self.chunk_crc.update(&self.buf[at..]);
        self.note_message(slot, log_time, (MESSAGE_HEAD + len) as u64);
        Ok(len)
    }

    /// Appends a Message record with the given data (see [`McapOut::message_with`]).
    pub fn message(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> io::Result<usize> {
        if MESSAGE_HEAD + data.len() <= self.buf.capacity() {
            return self.message_with(channel, sequence, log_time, publish_time, data.len(), |b| {
                b.extend_from_slice(data)
            });
        }
        // Longer than the buffer (not a message this clip was made for): straight through.
        let slot = self.slot(channel)?;
        self.open_chunk()?;
        let mut head = [0u8; MESSAGE_HEAD];
        head[0] = op::MESSAGE;
        head[1..9].copy_from_slice(&((MESSAGE_FIELDS + data.len()) as u64).to_le_bytes());
        head[9..11].copy_from_slice(&channel.to_le_bytes());
        head[11..15].copy_from_slice(&sequence.to_le_bytes());
        head[15..23].copy_from_slice(&log_time.to_le_bytes());
        head[23..31].copy_from_slice(&publish_time.to_le_bytes());
        self.put(&head)?;
        self.put(data)?;
        self.note_message(slot, log_time, (MESSAGE_HEAD + data.len()) as u64);
        Ok(data.len())
    }

    /// Indexes and counts a message just written into the open chunk.
    fn note_message(&mut self, slot: usize, log_time: u64, record_len: u64) {
        let chunk = self.chunk.as_mut().expect("a chunk is open");
        let c = &mut self.channels[slot];
        c.index.push([log_time, chunk.size]);
        c.messages += 1;
        chunk.size += record_len;
        let widen = |t: Option<(u64, u64)>| match t {
            None => Some((log_time, log_time)),
            Some((a, b)) => Some((a.min(log_time), b.max(log_time))),
        };
        chunk.times = widen(chunk.times);
        self.times = widen(self.times);
    }

    /// Closes the open chunk, if any: its real header (in the buffer if it is still there,
    /// else written over the placeholder in the file), then its Message Index records, and its
    /// entry in the chunk indexes. Does not flush: the caller hands the buffer to the OS.
    pub fn close_chunk(&mut self) -> io::Result<()> {
        let Some(chunk) = self.chunk else {
            return Ok(());
        };
        let (start_time, end_time) = chunk.times.unwrap_or((0, 0));
        let crc = self.chunk_crc.clone().finalize();
        let mut h = [0u8; RECORD_HEAD + CHUNK_HEADER];
        h[0] = op::CHUNK;
        h[1..9].copy_from_slice(&(CHUNK_HEADER as u64 + chunk.size).to_le_bytes());
        h[9..17].copy_from_slice(&start_time.to_le_bytes());
        h[17..25].copy_from_slice(&end_time.to_le_bytes());
        h[25..33].copy_from_slice(&chunk.size.to_le_bytes());
        h[33..37].copy_from_slice(&crc.to_le_bytes());
        // h[37..41]: the compression string's length, 0 (uncompressed).
        h[41..49].copy_from_slice(&chunk.size.to_le_bytes());
        if chunk.start >= self.file_pos {
            let at = (chunk.start - self.file_pos) as usize;
            self.buf[at..at + h.len()].copy_from_slice(&h);
        } else {
            // The chunk's records first, then its header over the placeholder: the order
            // the `mcap` crate writes them in.
            self.flush()?;
            self.file.write_all_at(&h, chunk.start)?;
        }
        // The data section's CRC runs over the file in order: the header, then the records
        // (hashed apart while the header was not known).
        self.data_crc.update(&h);
        self.data_crc.combine(&self.chunk_crc);
        self.section = Section::Data;
        self.chunk = None;
        let chunk_end = chunk.start + (RECORD_HEAD + CHUNK_HEADER) as u64 + chunk.size;
        let mut entry = ChunkIndex {
            start_time,
            end_time,
            chunk_start: chunk.start,
            chunk_length: chunk_end - chunk.start,
            index_offsets: [(0, 0); MAX_CHANNELS],
            n_offsets: 0,
            index_length: 0,
            records_size: chunk.size,
        };
        for slot in 0..self.channels.len() {
            if self.channels[slot].index.is_empty() {
                continue;
            }
            let id = self.channels[slot].id;
            entry.index_offsets[entry.n_offsets] = (id, self.position());
            entry.n_offsets += 1;
            let n = self.channels[slot].index.len();
            let mut head = [0u8; RECORD_HEAD + 6];
            head[0] = op::MESSAGE_INDEX;
            head[1..9].copy_from_slice(&((6 + INDEX_ENTRY * n) as u64).to_le_bytes());
            head[9..11].copy_from_slice(&id.to_le_bytes());
            head[11..15].copy_from_slice(&((INDEX_ENTRY * n) as u32).to_le_bytes());
            self.put(&head)?;
            for i in 0..n {
                let [t, off] = self.channels[slot].index[i];
                let mut e = [0u8; INDEX_ENTRY];
                e[..8].copy_from_slice(&t.to_le_bytes());
                e[8..].copy_from_slice(&off.to_le_bytes());
                self.put(&e)?;
            }
            self.channels[slot].index.clear();
        }
        entry.index_length = self.position() - chunk_end;
        // Grows by doubling past CHUNK_INDEX_CAPACITY chunks: never per frame.
        self.chunk_indexes.push(entry);
        Ok(())
    }

    /// Chunks closed so far.
    pub fn chunks(&self) -> usize {
        self.chunk_indexes.len()
    }

    /// Messages written on `channel` so far.
    pub fn messages(&self, channel: u16) -> u64 {
        self.slot(channel).map_or(0, |s| self.channels[s].messages)
    }

    /// Closes the open chunk and writes Data End, the summary section, the footer and the end
    /// magic, and hands everything to the OS.
    pub fn finish(&mut self) -> io::Result<()> {
        self.close_chunk()?;
        let crc = self.data_crc.clone().finalize();
        let mut end = [0u8; RECORD_HEAD + 4];
        end[0] = op::DATA_END;
        end[1..9].copy_from_slice(&4u64.to_le_bytes());
        end[9..13].copy_from_slice(&crc.to_le_bytes());
        self.put_unhashed(&end)?;
        self.section = Section::Summary;
        let summary_start = self.position();
        let mut offsets: Vec<(u8, u64, u64)> = Vec::new();
        let mut group = |out: &mut McapOut, opcode: u8, records: &[Vec<u8>]| -> io::Result<()> {
            if records.is_empty() {
                return Ok(());
            }
            let start = out.position();
            for r in records {
                out.put(r)?;
            }
            offsets.push((opcode, start, out.position() - start));
            Ok(())
        };
        let schemas = std::mem::take(&mut self.schema_records);
        let channels = std::mem::take(&mut self.channel_records);
        group(self, op::SCHEMA, &schemas)?;
        group(self, op::CHANNEL, &channels)?;
        self.schema_records = schemas;
        self.channel_records = channels;
        let stats = [self.statistics()];
        group(self, op::STATISTICS, &stats)?;
        let chunks: Vec<Vec<u8>> = self.chunk_indexes.iter().map(chunk_index_record).collect();
        group(self, op::CHUNK_INDEX, &chunks)?;
        let meta: Vec<Vec<u8>> = self
            .metadata_index
            .iter()
            .map(|(at, len, name)| {
                record(op::METADATA_INDEX, |r| {
                    r.extend_from_slice(&at.to_le_bytes());
                    r.extend_from_slice(&len.to_le_bytes());
                    string(r, name);
                })
            })
            .collect();
        group(self, op::METADATA_INDEX, &meta)?;
        let offsets_start = self.position();
        for (opcode, start, len) in offsets {
            let r = record(op::SUMMARY_OFFSET, |r| {
                r.push(opcode);
                r.extend_from_slice(&start.to_le_bytes());
                r.extend_from_slice(&len.to_le_bytes());
            });
            self.put(&r)?;
        }
        // The footer's CRC covers the summary section and the footer up to the CRC itself.
        let mut footer = [0u8; RECORD_HEAD + 20];
        footer[0] = op::FOOTER;
        footer[1..9].copy_from_slice(&20u64.to_le_bytes());
        footer[9..17].copy_from_slice(&summary_start.to_le_bytes());
        footer[17..25].copy_from_slice(&offsets_start.to_le_bytes());
        self.summary_crc.update(&footer[..25]);
        let crc = self.summary_crc.clone().finalize();
        footer[25..29].copy_from_slice(&crc.to_le_bytes());
        self.put_unhashed(&footer)?;
        self.put_unhashed(MAGIC)?;
        self.flush()
    }

    /// The Statistics record: message counts (in total and per channel with messages), the
    /// record counts, and the log time range of every message.
    fn statistics(&self) -> Vec<u8> {
        let (start, end) = self.times.unwrap_or((0, 0));
        let with_messages = || self.channels.iter().filter(|c| c.messages > 0);
        record(op::STATISTICS, |r| {
            let total: u64 = self.channels.iter().map(|c| c.messages).sum();
            r.extend_from_slice(&total.to_le_bytes());
            r.extend_from_slice(&(self.schema_records.len() as u16).to_le_bytes());
            r.extend_from_slice(&(self.channels.len() as u32).to_le_bytes());
            r.extend_from_slice(&0u32.to_le_bytes()); // attachments
            r.extend_from_slice(&(self.metadata_index.len() as u32).to_le_bytes());
            r.extend_from_slice(&(self.chunk_indexes.len() as u32).to_le_bytes());
            r.extend_from_slice(&start.to_le_bytes());
            r.extend_from_slice(&end.to_le_bytes());
            r.extend_from_slice(&((with_messages().count() * 10) as u32).to_le_bytes());
            for c in with_messages() {
                r.extend_from_slice(&c.id.to_le_bytes());
                r.extend_from_slice(&c.messages.to_le_bytes());
            }
        })
    }
}

/// The Chunk Index record of one chunk.
fn chunk_index_record(c: &ChunkIndex) -> Vec<u8> {
    record(op::CHUNK_INDEX, |r| {
        r.extend_from_slice(&c.start_time.to_le_bytes());
        r.extend_from_slice(&c.end_time.to_le_bytes());
        r.extend_from_slice(&c.chunk_start.to_le_bytes());
        r.extend_from_slice(&c.chunk_length.to_le_bytes());
        r.extend_from_slice(&((c.n_offsets * 10) as u32).to_le_bytes());
        for &(id, at) in &c.index_offsets[..c.n_offsets] {
            r.extend_from_slice(&id.to_le_bytes());
            r.extend_from_slice(&at.to_le_bytes());
        }
        r.extend_from_slice(&c.index_length.to_le_bytes());
        string(r, ""); // compression: none
        r.extend_from_slice(&c.records_size.to_le_bytes()); // compressed size
        r.extend_from_slice(&c.records_size.to_le_bytes()); // uncompressed size
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scratch folder of the test (removed when it passes) and `name` in it.
    fn temp(name: &str) -> (crate::scratch::Scratch, std::path::PathBuf) {
        let d = crate::scratch::scratch_dir("mcapout");
        let p = d.join(name);
        (d, p)
    }

    /// Reads `bytes` with the `mcap` crate: (topic, sequence, log time, data) of every message,
    /// after checking every CRC.
    fn read_checked(bytes: &[u8]) -> Vec<(String, u32, u64, Vec<u8>)> {
        use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
        let mut lin = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_validate_chunk_crcs(true)
                .with_validate_data_section_crc(true)
                .with_validate_summary_section_crc(true),
        );
        let mut fed = false;
        while let Some(e) = lin.next_event() {
            if let LinearReadEvent::ReadRequest(n) = e.unwrap() {
                let n = if fed { 0 } else { n.max(bytes.len()) };
                lin.insert(n)[..n].copy_from_slice(&bytes[..n]);
                lin.notify_read(n);
                fed = true;
            }
        }
        mcap::MessageStream::new(bytes)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (
                    m.channel.topic.clone(),
                    m.sequence,
                    m.log_time,
                    m.data.to_vec(),
                )
            })
            .collect()
    }

    #[test]
    fn a_message_longer_than_the_buffer_goes_straight_through() {
        let (_dir, path) = temp("long.mcap");
        let file = File::create(&path).unwrap();
        let mut out = McapOut::create(file, "", "test", 16, 4).unwrap();
        let s = out.add_schema("s", "jsonschema", b"{}").unwrap();
        let c = out.add_channel(s, "/t", "json", &BTreeMap::new()).unwrap();
        // 3 MiB: more than the 2 MiB buffer this writer was made with.
        let long: Vec<u8> = (0..3 << 20).map(|i| (i % 253) as u8).collect();
        assert!(long.len() > out.buf.capacity());
        out.message(c, 1, 10, 10, b"short").unwrap();
        out.message(c, 2, 20, 20, &long).unwrap();
        out.message(c, 3, 30, 30, b"after").unwrap();
        out.close_chunk().unwrap();
        out.message(c, 4, 5, 5, b"next chunk").unwrap();
        out.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let got = read_checked(&bytes);
        assert_eq!(got.len(), 4);
        assert_eq!(got[1], ("/t".to_string(), 2, 20, long));
        assert_eq!(got[3].3, b"next chunk");
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.chunk_indexes.len(), 2);
        let stats = summary.stats.unwrap();
        assert_eq!((stats.message_start_time, stats.message_end_time), (5, 30));
        assert_eq!(stats.channel_message_counts[&c], 4);
    }

    #[test]
    fn a_clip_with_no_message_is_valid_and_has_no_chunk() {
        let (_dir, path) = temp("empty.mcap");
        let file = File::create(&path).unwrap();
        let mut out = McapOut::create(file, "", "test", 16, 4).unwrap();
        let s = out.add_schema("s", "jsonschema", b"{}").unwrap();
        out.add_channel(s, "/t", "json", &BTreeMap::new()).unwrap();
        let mut m = BTreeMap::new();
        m.insert("k".to_string(), "v".to_string());
        out.write_metadata("meta", &m).unwrap();
        out.close_chunk().unwrap();
        out.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(read_checked(&bytes).is_empty());
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert!(summary.chunk_indexes.is_empty());
        let stats = summary.stats.unwrap();
        assert_eq!((stats.message_count, stats.chunk_count), (0, 0));
        assert_eq!(summary.channels[&1].topic, "/t");
        assert_eq!(
            mcap::read::metadata(&bytes, &summary.metadata_indexes[0])
                .unwrap()
                .metadata,
            m
        );
    }

    #[test]
    fn too_many_channels_is_an_error_not_a_panic() {
        let (_dir, path) = temp("many.mcap");
        let file = File::create(&path).unwrap();
        let mut out = McapOut::create(file, "", "test", 16, 4).unwrap();
        for i in 0..MAX_CHANNELS {
            out.add_channel(0, &format!("/{i}"), "json", &BTreeMap::new())
                .unwrap();
        }
        let e = out
            .add_channel(0, "/one-more", "json", &BTreeMap::new())
            .unwrap_err();
        assert!(e.to_string().contains("channels"), "{e}");
        assert!(out.message(99, 1, 1, 1, b"x").is_err(), "unknown channel");
    }
}
