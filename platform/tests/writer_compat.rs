//! Our MCAP writer against the `mcap` crate: a clip written by [`ClipWriter`] holds exactly the
//! messages the old writer (the crate's `Writer`, `support/old_writer.rs`) writes for the same
//! calls -- channels, schemas, channel metadata, sequence numbers, log and publish times, data,
//! in order -- as the crate's reader sees them; every CRC (chunks, data section, summary) is
//! real and checked by the crate's reader; the summary's statistics, chunk indexes, message
//! indexes and metadata index match what was written, counted independently by the test.

#[path = "support/old_writer.rs"]
mod old_writer;

use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mesopic_pipeline::{CfaTile, FrameMeta};
use mesopic_platform::recording::schema::{
    PROCESSED_TOPIC, RAW_TOPIC, SCENE_TOPIC, TELEMETRY_TOPIC,
};
use mesopic_platform::recording::{
    ClipReader, ClipWriter, RecordingOptions, SceneTruth, Telemetry,
};
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};
use old_writer::OldWriter;
use std::collections::BTreeMap;
use std::path::Path;

// The shared scratch folders of the tests (one per test, removed when it passes).
#[path = "../../tests/src/scratch.rs"]
mod scratch;
use scratch::scratch_dir;

fn dir() -> scratch::Scratch {
    scratch_dir("compat")
}

const FRAMES: u64 = 47;

fn format() -> FrameFormat {
    FrameFormat {
        width: 96,
        height: 64,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: CfaTile::default(),
    }
}

/// Frame `seq`'s timestamp: 30 fps, except that frame 20 jumps back before frame 0 (a clock
/// step): the statistics' start time must be the least log time, not the first.
fn timestamp(seq: u64) -> u64 {
    if seq == 20 {
        1_000
    } else {
        7_000_000_000 + seq * 33_333_333
    }
}

fn options() -> RecordingOptions {
    let mut metadata = BTreeMap::new();
    metadata.insert("scenario".to_string(), "compat".to_string());
    metadata.insert("seed".to_string(), "7".to_string());
    RecordingOptions {
        // 5 frames a chunk, or fewer when 40 kB (three 12 kB frames and their side
        // messages) come first: chunks close both ways.
        chunk_size: 40_000,
        flush_every_frames: 5,
        processed: Some((24, 16)),
        telemetry: true,
        scene: true,
        metadata,
    }
}

/// The calls of one recording, made on either writer: raw and processed on every frame,
/// telemetry on every other, scene on every third.
fn record(
    mut raw: impl FnMut(&RawFrameBuf, &FrameInfo),
    mut processed: impl FnMut(&[u8], u64),
    mut telemetry: impl FnMut(&Telemetry),
    mut scene: impl FnMut(&SceneTruth),
) {
    let f = format();
    let mut buf = RawFrameBuf::new(f);
    for seq in 0..FRAMES {
        for (i, v) in buf.data_mut().iter_mut().enumerate() {
            *v = ((i as u64 * 31 + seq * 977) % 4096) as u16;
        }
        let t = timestamp(seq);
        let info = FrameInfo {
            meta: FrameMeta {
                sequence: seq,
                timestamp_ns: t,
                exposure_s: 0.002 * (1 + seq % 3) as f64,
                analogue_gain: 1.5,
            },
            bracket_index: (seq % 3) as u8,
            bracket_count: 3,
        };
        raw(&buf, &info);
        let rgb: Vec<u8> = (0..3 * 24 * 16)
            .map(|i| ((i + seq as usize) % 256) as u8)
            .collect();
        processed(&rgb, t);
        if seq % 2 == 0 {
            let mut tm = Telemetry {
                timestamp_ns: t,
                sequence: seq,
                l_cones: seq as f64 * 0.5,
                ..Telemetry::default()
            };
            tm.stages[0] = ("merge", 3.25);
            tm.n_stages = 1;
            telemetry(&tm);
        }
        if seq % 3 == 0 {
            let mut s = SceneTruth {
                timestamp_ns: t,
                sequence: seq,
                scene_time_s: seq as f64 / 30.0,
                white_cd_m2: 0.01,
                white_scotopic_cd_m2: 0.02,
                lights: [("", 0.0); 8],
                n_lights: 1,
            };
            s.lights[0] = ("moon", 0.01);
            scene(&s);
        }
    }
}

fn write_new(path: &Path) {
    let w = std::cell::RefCell::new(ClipWriter::create(path, format(), &options()).unwrap());
    record(
        |b, i| w.borrow_mut().write_raw(b, i).unwrap(),
        |rgb, t| w.borrow_mut().write_processed(rgb, t).unwrap(),
        |t| w.borrow_mut().write_telemetry(t).unwrap(),
        |s| w.borrow_mut().write_scene(s).unwrap(),
    );
    assert_eq!(w.into_inner().finish().unwrap(), FRAMES);
}

fn write_old(path: &Path) {
    let w = std::cell::RefCell::new(OldWriter::create(path, format(), &options()));
    record(
        |b, i| w.borrow_mut().write_raw(b, i),
        |rgb, t| w.borrow_mut().write_processed(rgb, t),
        |t| w.borrow_mut().write_telemetry(t),
        |s| w.borrow_mut().write_scene(s),
    );
    w.into_inner().finish();
}

/// Everything the crate's reader says about one message.
#[derive(Debug, PartialEq)]
struct Seen {
    topic: String,
    channel_id: u16,
    message_encoding: String,
    channel_metadata: BTreeMap<String, String>,
    schema: Option<(u16, String, String, Vec<u8>)>,
    sequence: u32,
    log_time: u64,
    publish_time: u64,
    data: Vec<u8>,
}

fn messages(bytes: &[u8]) -> Vec<Seen> {
    mcap::MessageStream::new(bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            Seen {
                topic: m.channel.topic.clone(),
                channel_id: m.channel.id,
                message_encoding: m.channel.message_encoding.clone(),
                channel_metadata: m.channel.metadata.clone(),
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map(|s| (s.id, s.name.clone(), s.encoding.clone(), s.data.to_vec())),
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: m.data.to_vec(),
            }
        })
        .collect()
}

/// Reads `bytes` linearly with every CRC check of the crate's reader on (chunks, data section,
/// summary section); the first error, if any.
fn linear_read_checked(bytes: &[u8]) -> Result<(), mcap::McapError> {
    let mut lin = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true),
    );
    let mut fed = false;
    while let Some(e) = lin.next_event() {
        if let LinearReadEvent::ReadRequest(n) = e? {
            let n = if fed { 0 } else { n.max(bytes.len()) };
            lin.insert(n)[..n].copy_from_slice(&bytes[..n]);
            lin.notify_read(n);
            fed = true;
        }
    }
    Ok(())
}

/// The CRC fields of the top-level Chunk records, and the Data End record's, by walking the
/// records' lengths.
fn crc_fields(bytes: &[u8]) -> (Vec<u32>, u32) {
    let mut pos = 8;
    let mut chunks = Vec::new();
    loop {
        let opcode = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let body = &bytes[pos + 9..pos + 9 + len];
        match opcode {
            0x06 => chunks.push(u32::from_le_bytes(body[24..28].try_into().unwrap())),
            0x0F => return (chunks, u32::from_le_bytes(body[..4].try_into().unwrap())),
            _ => {}
        }
        pos += 9 + len;
    }
}

#[test]
fn our_clips_hold_the_old_writers_messages_and_true_crcs() {
    let d = dir();
    let (new_path, old_path) = (d.join("new.mcap"), d.join("old.mcap"));
    write_new(&new_path);
    write_old(&old_path);
    let new = std::fs::read(&new_path).unwrap();
    let old = std::fs::read(&old_path).unwrap();

    // The same messages, in the same order, with the same channels and schemas.
    let (seen_new, seen_old) = (messages(&new), messages(&old));
    let want = FRAMES * 2 + FRAMES.div_ceil(2) + FRAMES.div_ceil(3);
    assert_eq!(seen_new.len() as u64, want);
    for (i, (a, b)) in seen_new.iter().zip(&seen_old).enumerate() {
        assert_eq!(a, b, "message {i}");
    }
    assert_eq!(seen_new.len(), seen_old.len());
    assert_eq!(seen_new[0].topic, RAW_TOPIC);
    assert_eq!(
        seen_new[0].channel_metadata["cfa"],
        format().cfa.to_string()
    );

    // Our reader gives the same report for both files.
    let (mut rep_new, rep_old) = (
        mesopic_platform::recording::inspect(&new_path).unwrap(),
        mesopic_platform::recording::inspect(&old_path).unwrap(),
    );
    rep_new.path = rep_old.path.clone();
    assert_eq!(rep_new, rep_old);
    assert_eq!(rep_new.metadata["scenario"], "compat");
    assert!(rep_new.truncated.is_none());
    let mut r = ClipReader::open(&new_path).unwrap();
    let mut buf = RawFrameBuf::new(r.format());
    let mut n = 0;
    while r.next_raw(&mut buf).unwrap().is_some() {
        n += 1;
    }
    assert_eq!(n, FRAMES);

    // Every CRC is computed (none is the "not computed" 0) and passes the crate's checks.
    linear_read_checked(&new).unwrap();
    let (chunk_crcs, data_crc) = crc_fields(&new);
    assert!(chunk_crcs.len() >= 10, "{} chunks", chunk_crcs.len());
    assert!(chunk_crcs.iter().all(|&c| c != 0));
    assert_ne!(data_crc, 0);
    let footer = mcap::read::footer(&new).unwrap();
    assert_ne!(footer.summary_crc, 0);
    assert_ne!(
        footer.summary_offset_start, 0,
        "summary offsets are written"
    );
    // A flipped bit in a frame's samples fails its chunk's CRC; one in the summary fails the
    // summary's.
    let summary = mcap::Summary::read(&new).unwrap().unwrap();
    let mut bad = new.clone();
    let at = summary.chunk_indexes[1].chunk_start_offset as usize + 49 + 31 + 100;
    bad[at] ^= 0x10;
    let e = linear_read_checked(&bad).unwrap_err();
    assert!(matches!(e, mcap::McapError::BadChunkCrc { .. }), "{e}");
    let mut bad = new.clone();
    bad[footer.summary_start as usize + 20] ^= 0x01;
    let e = linear_read_checked(&bad).unwrap_err();
    assert!(matches!(e, mcap::McapError::BadSummaryCrc { .. }), "{e}");
    // Damage outside chunks (a Message Index) fails the data section's CRC.
    let mut bad = new.clone();
    let ci = &summary.chunk_indexes[2];
    let at = (ci.chunk_start_offset + ci.chunk_length) as usize + 9 + 6 + 3;
    bad[at] ^= 0x01;
    let e = linear_read_checked(&bad).unwrap_err();
    assert!(matches!(e, mcap::McapError::BadDataCrc { .. }), "{e}");
}

#[test]
fn the_summary_counts_what_was_written() {
    let d = dir();
    let path = d.join("summary.mcap");
    write_new(&path);
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    let stats = summary.stats.as_ref().expect("statistics");

    // Counted by hand from `record`: 47 raw and processed, 24 telemetry, 16 scene.
    let per_topic: BTreeMap<&str, u64> = [
        (RAW_TOPIC, FRAMES),
        (PROCESSED_TOPIC, FRAMES),
        (TELEMETRY_TOPIC, FRAMES.div_ceil(2)),
        (SCENE_TOPIC, FRAMES.div_ceil(3)),
    ]
    .into_iter()
    .collect();
    let got: BTreeMap<&str, u64> = stats
        .channel_message_counts
        .iter()
        .map(|(id, n)| (summary.channels[id].topic.as_str(), *n))
        .collect();
    assert_eq!(got, per_topic);
    assert_eq!(stats.message_count, per_topic.values().sum::<u64>());
    // The least log time is frame 20's (its clock stepped back), the greatest frame 46's.
    assert_eq!(stats.message_start_time, 1_000);
    assert_eq!(stats.message_end_time, timestamp(FRAMES - 1));
    assert_eq!(stats.schema_count, 4);
    assert_eq!(stats.channel_count, 4);
    assert_eq!(stats.metadata_count, 1);
    assert_eq!(stats.attachment_count, 0);
    assert_eq!(stats.chunk_count as usize, summary.chunk_indexes.len());

    // Every message is in exactly one chunk's message index, at a Message record with that
    // log time; chunk times bound their messages; chunks end where their indexes start.
    let mut indexed: BTreeMap<u16, u64> = BTreeMap::new();
    let mut last_end = 0;
    for ci in &summary.chunk_indexes {
        assert!(ci.chunk_start_offset >= last_end);
        last_end = ci.chunk_start_offset + ci.chunk_length + ci.message_index_length;
        assert_eq!(ci.compression, "");
        assert_eq!(ci.compressed_size, ci.uncompressed_size);
        assert_eq!(ci.chunk_length, 9 + 40 + ci.uncompressed_size);
        let records = ci.chunk_start_offset + 9 + 40;
        for (channel, entries) in summary.read_message_indexes(&bytes, ci).unwrap() {
            for e in entries {
                let at = (records + e.offset) as usize;
                assert_eq!(bytes[at], 0x05, "a Message record at {at}");
                assert_eq!(&bytes[at + 9..at + 11], &channel.id.to_le_bytes());
                let log = u64::from_le_bytes(bytes[at + 15..at + 23].try_into().unwrap());
                assert_eq!(log, e.log_time);
                assert!(log >= ci.message_start_time && log <= ci.message_end_time);
                *indexed.entry(channel.id).or_default() += 1;
            }
        }
    }
    assert_eq!(indexed, stats.channel_message_counts);

    // The metadata index points at the clip's metadata record.
    assert_eq!(summary.metadata_indexes.len(), 1);
    let m = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap();
    assert_eq!(m.name, "mesopic.clip");
    assert_eq!(m.metadata, options().metadata);
}

#[test]
fn a_dropped_writer_still_finishes_the_clip() {
    let d = dir();
    let path = d.join("dropped.mcap");
    {
        let mut w = ClipWriter::create(&path, format(), &RecordingOptions::default()).unwrap();
        let mut buf = RawFrameBuf::new(format());
        buf.data_mut().fill(100);
        for seq in 0..3 {
            let info = FrameInfo {
                meta: FrameMeta {
                    sequence: seq,
                    timestamp_ns: timestamp(seq),
                    exposure_s: 0.01,
                    analogue_gain: 1.0,
                },
                bracket_index: 0,
                bracket_count: 1,
            };
            w.write_raw(&buf, &info).unwrap();
        }
    }
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    assert_eq!(summary.stats.unwrap().message_count, 3);
    linear_read_checked(&bytes).unwrap();
}
