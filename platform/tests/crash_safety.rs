//! Crash safety of clips: a recording cut at any byte (a power loss, an interrupted copy) or
//! left behind by a killed writer (its last chunk never closed) gives back exactly the frames
//! whose bytes are complete in the file, identical to the frames written; the official Python
//! `mcap` reader reads the complete chunks of the same files; a write that hits the file-size
//! limit (`ulimit -f`, the stand-in for a full disk) is a clear error and leaves a valid file;
//! a full device (`/dev/full`) is a clear "disk full" error.
//!
//! The expected frame count for a cut is worked out independently of the reader: from the
//! finished file's summary (chunk indexes) and message indexes, which give every raw message's
//! byte range.

use mesopic_pipeline::{CfaTile, FrameMeta};
use mesopic_platform::recording::schema::{RAW_TOPIC, TELEMETRY_TOPIC};
use mesopic_platform::recording::{
    ClipError, ClipReader, ClipWriter, FlushPolicy, RecordingOptions, SyncPolicy, Telemetry,
    WriteFailureKind,
};
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};
use std::path::Path;
use std::process::Command;

// The shared scratch folders of the tests (one per test, removed when it passes).
#[path = "../../tests/src/scratch.rs"]
mod scratch;
use scratch::scratch_dir;

/// 128x64 frames: 16 KiB each, so that an open chunk of 150 frames outgrows the writer's
/// 2 MiB buffer and part of it reaches the file before the chunk is closed (what a killed
/// recording leaves behind).
fn format() -> FrameFormat {
    FrameFormat {
        width: 128,
        height: 64,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: CfaTile::default(),
    }
}

/// SplitMix64: the seeded generator of cut offsets and pixel noise.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

/// Frame `seq`: 12-bit noise seeded by the sequence number, and its metadata.
fn frame(f: FrameFormat, seq: u64) -> (RawFrameBuf, FrameInfo) {
    let mut b = RawFrameBuf::new(f);
    let mut rng = Rng(seq.wrapping_mul(0x1234_5678_9ABC_DEF1) ^ 0xC11F);
    for v in b.data_mut() {
        *v = (rng.next() % 4096) as u16;
    }
    b.set_frame_fields(f, 0).unwrap();
    let info = FrameInfo {
        meta: FrameMeta {
            sequence: seq,
            timestamp_ns: 5_000_000_000 + seq * 33_333_333,
            exposure_s: 0.001 * (1 + seq % 4) as f64,
            analogue_gain: 1.0,
        },
        bracket_index: 0,
        bracket_count: 1,
    };
    (b, info)
}

/// Byte ranges of a finished clip's raw messages, and the end of every chunk (with the raw
/// messages it holds), from its summary and message indexes.
struct Layout {
    /// (start, end) of each raw frame's Message record, in frame order.
    raw: Vec<(u64, u64)>,
    /// (end of the chunk record, raw frames in chunks up to and including it).
    chunk_ends: Vec<(u64, usize)>,
    /// Where each chunk record starts (its header is the placeholder while it is open).
    chunk_starts: Vec<u64>,
}

fn layout(bytes: &[u8]) -> Layout {
    let summary = mcap::Summary::read(bytes)
        .unwrap()
        .expect("the clip has a summary");
    let mut raw = Vec::new();
    let mut chunk_ends = Vec::new();
    let mut chunk_starts = Vec::new();
    for ci in &summary.chunk_indexes {
        assert_eq!(ci.compression, "", "the writer writes uncompressed chunks");
        // Chunk records start after the opcode, the length and the 40-byte header.
        let data_start = ci.chunk_start_offset + 9 + 40;
        // A chunk with no message (the schemas and channels, closed by `create`) has no index.
        if ci.message_index_offsets.is_empty() {
            continue;
        }
        let indexes = summary.read_message_indexes(bytes, ci).unwrap();
        for (channel, entries) in indexes {
            if channel.topic != RAW_TOPIC {
                continue;
            }
            for e in entries {
                let at = (data_start + e.offset) as usize;
                assert_eq!(bytes[at], 0x05, "a message record at {at}");
                let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap());
                raw.push((at as u64, at as u64 + 9 + len));
            }
        }
        raw.sort();
        chunk_ends.push((ci.chunk_start_offset + ci.chunk_length, raw.len()));
        chunk_starts.push(ci.chunk_start_offset);
    }
    Layout {
        raw,
        chunk_ends,
        chunk_starts,
    }
}

impl Layout {
    /// Raw frames whose Message record ends at or before `cut`.
    fn whole_frames(&self, cut: u64) -> usize {
        self.raw.iter().filter(|&&(_, end)| end <= cut).count()
    }

    /// Raw frames in chunk records that end at or before `cut` (what a reader that needs
    /// whole chunks, like the Python one, can give back).
    fn frames_in_whole_chunks(&self, cut: u64) -> usize {
        self.chunk_ends
            .iter()
            .filter(|&&(end, _)| end <= cut)
            .map(|&(_, n)| n)
            .max()
            .unwrap_or(0)
    }
}

/// Reads `path` with the reader and returns (frames delivered, salvaged, truncated?), checking
/// every frame against the written ones (pixels every `pixel_every`-th frame, metadata all).
fn read_back(path: &Path, pixel_every: u64) -> Result<(u64, u64, bool), ClipError> {
    let f = format();
    let mut r = ClipReader::open(path)?;
    assert_eq!(r.format(), f);
    let mut buf = RawFrameBuf::new(f);
    let mut k = 0u64;
    while let Some(info) = r.next_raw(&mut buf)? {
        let (want, want_info) = frame(f, k);
        assert_eq!(info, want_info, "{}: frame {k}", path.display());
        if k.is_multiple_of(pixel_every) {
            assert!(
                buf.data() == want.data(),
                "{}: pixels of {k}",
                path.display()
            );
        }
        k += 1;
    }
    assert_eq!(r.report().frames, k);
    assert_eq!(r.report().bad_frames, 0, "{:?}", r.report().first_bad);
    Ok((k, r.salvaged_frames(), r.report().truncated.is_some()))
}

/// 310 frames with telemetry on every third, chunks closed every 160 frames: a finished clip
/// and a snapshot of the same file taken before the second chunk closed (the state a SIGKILL
/// leaves: the open chunk's placeholder header and as much of its data as left the writer's
/// buffer). Returns (finished bytes, snapshot bytes, frames durable at the snapshot).
fn finished_and_killed(d: &Path) -> (Vec<u8>, Vec<u8>, u64) {
    let path = d.join("recording.mcap");
    let f = format();
    let opts = RecordingOptions {
        chunk_size: 64 << 20,
        flush_every_frames: 160,
        telemetry: true,
        ..RecordingOptions::default()
    };
    let mut w = ClipWriter::create(&path, f, &opts).unwrap();
    for seq in 0..310u64 {
        let (b, info) = frame(f, seq);
        w.write_raw(&b, &info).unwrap();
        if seq % 3 == 0 {
            w.write_telemetry(&Telemetry {
                timestamp_ns: info.meta.timestamp_ns,
                sequence: seq,
                l_cones: seq as f64,
                ..Telemetry::default()
            })
            .unwrap();
        }
    }
    let killed = std::fs::read(&path).unwrap();
    let durable = w.durable_frames();
    assert_eq!(durable, 160);
    w.finish().unwrap();
    (std::fs::read(&path).unwrap(), killed, durable)
}

#[test]
fn cuts_at_random_offsets_recover_exactly_the_whole_frames() {
    let d = scratch_dir("cuts");
    let (full, killed, durable) = finished_and_killed(&d);
    let lay = layout(&full);
    assert_eq!(lay.raw.len(), 310);
    assert_eq!(lay.chunk_starts.len(), 2, "two chunks of frames");

    // The killed file is the finished one's prefix except for the open chunk's header (a
    // placeholder of 49 bytes), and it holds frames of the open chunk: the salvage case.
    let open_chunk = lay.chunk_starts[1] as usize;
    assert!(killed.len() > open_chunk + 49 && killed.len() < full.len());
    assert_eq!(killed[..open_chunk], full[..open_chunk]);
    assert_ne!(
        killed[open_chunk..open_chunk + 49],
        full[open_chunk..open_chunk + 49]
    );
    assert_eq!(
        killed[open_chunk + 49..],
        full[open_chunk + 49..killed.len()]
    );
    let in_killed = lay.whole_frames(killed.len() as u64);
    assert!(
        in_killed > durable as usize + 100,
        "{in_killed} whole frames in the killed file, {durable} in closed chunks"
    );

    let work = d.join("cut.mcap");
    for (name, bytes, seed) in [("finished", &full, 8u64), ("killed", &killed, 9)] {
        let len = bytes.len() as u64;
        let mut rng = Rng(seed);
        // Random offsets, the whole file, and each side of a few frame and chunk ends.
        let mut cuts: Vec<u64> = (0..70).map(|_| rng.below(len + 1)).collect();
        cuts.push(len);
        for &(start, end) in lay.raw.iter().step_by(37) {
            cuts.extend([start, end - 1, end, end + 1]);
        }
        for &(end, _) in &lay.chunk_ends {
            cuts.extend([end - 1, end, end + 1]);
        }
        cuts.retain(|&c| c <= len);
        let mut salvaged_total = 0;
        for (i, &cut) in cuts.iter().enumerate() {
            std::fs::write(&work, &bytes[..cut as usize]).unwrap();
            let want = lay.whole_frames(cut) as u64;
            match read_back(&work, if i % 8 == 0 { 1 } else { 97 }) {
                Ok((got, salvaged, truncated)) => {
                    assert_eq!(got, want, "{name} cut at {cut} of {len}");
                    let complete = name == "finished" && cut == len;
                    assert_eq!(
                        truncated, !complete,
                        "{name} cut at {cut}: truncation reported"
                    );
                    salvaged_total += salvaged;
                }
                Err(e) => {
                    // Nothing to recover (a cut before the first frame): a clear error.
                    assert_eq!(want, 0, "{name} cut at {cut}: {e}");
                    assert!(
                        matches!(e, ClipError::NotMcap(_) | ClipError::NoRawChannel(_)),
                        "{name} cut at {cut}: {e}"
                    );
                }
            }
        }
        if name == "killed" {
            assert!(salvaged_total > 0, "some cuts land in the unfinished chunk");
        }
    }
}

/// Runs the official Python reader linearly (`NonSeekingReader`: a truncated file has no
/// footer to seek from) and returns (raw frames read, their sequence numbers in order,
/// whether it raised at the end).
fn python_read(path: &Path) -> (u64, Vec<u64>, bool) {
    let script = r#"
import json, struct, sys
try:
    from mcap.reader import NonSeekingReader
except ImportError:
    print("MISSING_MCAP_MODULE", file=sys.stderr); sys.exit(3)
seqs, err = [], None
with open(sys.argv[1], "rb") as f:
    try:
        for schema, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
            if channel.topic == "/mesopic/raw":
                seqs.append(struct.unpack_from("<Q", message.data, 4)[0])
    except Exception as e:
        err = type(e).__name__ + ": " + str(e)
print(json.dumps({"seqs": seqs, "error": err}))
"#;
    let out = Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(path)
        .output()
        .expect("python3 runs (install Python 3 and `pip install mcap`)");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("MISSING_MCAP_MODULE"),
        "python3 has no `mcap` module: `pip install mcap` (CI installs it)"
    );
    assert!(out.status.success(), "python reader failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let seqs: Vec<u64> = v["seqs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_u64().unwrap())
        .collect();
    (seqs.len() as u64, seqs, !v["error"].is_null())
}

#[test]
fn the_python_reader_reads_the_whole_chunks_of_cut_and_killed_clips() {
    let d = scratch_dir("python");
    let (full, killed, _) = finished_and_killed(&d);
    let lay = layout(&full);
    let work = d.join("cut.mcap");
    let mut rng = Rng(77);
    let mut cases = vec![(&full, full.len() as u64), (&killed, killed.len() as u64)];
    for _ in 0..3 {
        cases.push((&full, rng.below(full.len() as u64)));
    }
    // Just after the first chunk's record, inside its message indexes.
    cases.push((&full, lay.chunk_ends[0].0 + 3));
    for (bytes, cut) in cases {
        std::fs::write(&work, &bytes[..cut as usize]).unwrap();
        let (n, seqs, raised) = python_read(&work);
        let want = lay.frames_in_whole_chunks(cut) as u64;
        assert_eq!(n, want, "python, cut at {cut} of {}", bytes.len());
        assert_eq!(seqs, (0..want).collect::<Vec<_>>());
        let complete = cut == full.len() as u64 && bytes.len() == full.len();
        assert_eq!(raised, !complete, "python raises at a cut, not at the end");
        // Ours gives back at least as much: every whole frame.
        let ours = read_back(&work, 50).map(|r| r.0).unwrap_or(0);
        assert_eq!(ours, lay.whole_frames(cut) as u64);
        assert!(ours >= n);
    }
}

/// The child half of [`a_file_size_limit_is_a_clear_error_and_leaves_a_valid_file`]: runs only
/// when the parent starts this test binary under `ulimit -f` with `MESOPIC_FSIZE_CLIP` set.
#[test]
fn fsize_child_writes_until_the_limit() {
    let Ok(path) = std::env::var("MESOPIC_FSIZE_CLIP") else {
        return;
    };
    let f = format();
    let opts = RecordingOptions {
        flush_every_frames: 7,
        ..RecordingOptions::default()
    };
    let policy = FlushPolicy {
        sync: SyncPolicy::EveryChunk,
        ..FlushPolicy::from_options(&opts)
    };
    let mut w = ClipWriter::create_with_policy(Path::new(&path), f, &opts, policy).unwrap();
    let mut error = None;
    for seq in 0..10_000u64 {
        let (b, info) = frame(f, seq);
        if let Err(e) = w.write_raw(&b, &info) {
            error = Some(e);
            break;
        }
    }
    let e = error.expect("the file-size limit stops the writer");
    // Later writes repeat the error; finishing does too.
    let (b, info) = frame(f, 0);
    assert_eq!(w.write_raw(&b, &info).unwrap_err(), e);
    let kind = w.failure().unwrap();
    let durable = w.durable_frames();
    let finish = w.finish().unwrap_err();
    println!(
        "FSIZE_RESULT {}",
        serde_json::json!({
            "error": e.to_string(),
            "finish_error": finish.to_string(),
            "kind": format!("{kind:?}"),
            "durable": durable,
            "bad_input": e.is_bad_input(),
        })
    );
}

#[test]
fn a_file_size_limit_is_a_clear_error_and_leaves_a_valid_file() {
    let d = scratch_dir("fsize");
    let clip = d.join("limited.mcap");
    let _ = std::fs::remove_file(&clip);
    let exe = std::env::current_exe().unwrap();
    // A 1 MiB limit (2048 blocks of 512 bytes in dash and POSIX sh; 2 MiB if the shell counts
    // KiB). SIGXFSZ ignored, so the write fails with EFBIG instead of killing the process; the
    // ignored disposition survives exec.
    let out = Command::new("sh")
        .arg("-c")
        // Under an emulator (CI's aarch64 run) the child runs through it too:
        // MESOPIC_TEST_RUNNER is inherited and split into words by the shell.
        .arg("trap '' XFSZ; ulimit -f 2048 && exec ${MESOPIC_TEST_RUNNER} \"$0\" fsize_child_writes_until_the_limit --exact --nocapture --test-threads 1")
        .arg(&exe)
        .env("MESOPIC_FSIZE_CLIP", &clip)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "child failed: {stdout}\n{stderr}");
    let line = stdout
        .lines()
        .find_map(|l| l.split_once("FSIZE_RESULT ").map(|(_, r)| r))
        .unwrap_or_else(|| panic!("no result from the child: {stdout}\n{stderr}"));
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    let msg = v["error"].as_str().unwrap();
    assert_eq!(v["kind"], format!("{:?}", WriteFailureKind::FileTooLarge));
    assert!(msg.contains("limited.mcap"), "names the file: {msg}");
    assert!(msg.contains("file size limit"), "says what happened: {msg}");
    assert!(msg.contains("recording stopped"), "{msg}");
    assert_eq!(v["finish_error"], v["error"]);
    assert_eq!(
        v["bad_input"], false,
        "a full disk is a runtime failure (exit 1)"
    );
    let durable = v["durable"].as_u64().unwrap();
    assert!(durable >= 7 && durable.is_multiple_of(7), "{durable}");
    assert!(std::fs::metadata(&clip).unwrap().len() <= 2 << 20);

    // The file is a complete MCAP: every durable frame, identical, and no truncation.
    let (frames, salvaged, truncated) = read_back(&clip, 1).unwrap();
    assert_eq!((frames, salvaged, truncated), (durable, 0, false));
    // The Python reader reads it to the end without an error.
    let (n, seqs, raised) = python_read(&clip);
    assert_eq!(n, durable);
    assert_eq!(seqs, (0..durable).collect::<Vec<_>>());
    assert!(
        !raised,
        "the Python reader reads the closed file to its end"
    );
}

#[test]
fn a_full_device_is_a_disk_full_error() {
    // /dev/full accepts the open and fails every write with ENOSPC.
    let full = Path::new("/dev/full");
    if !full.exists() {
        return;
    }
    let e = match ClipWriter::create(full, format(), &RecordingOptions::default()) {
        Ok(_) => panic!("writing to /dev/full cannot succeed"),
        Err(e) => e,
    };
    let msg = e.to_string();
    assert!(
        msg.contains("/dev/full") && msg.contains("disk full"),
        "{msg}"
    );
    assert!(!e.is_bad_input());
}

#[test]
fn closed_chunks_are_durable_and_synced_as_the_policy_says() {
    let d = scratch_dir("policy");
    let path = d.join("p.mcap");
    let f = format();
    let opts = RecordingOptions {
        flush_every_frames: 4,
        ..RecordingOptions::default()
    };
    let policy = FlushPolicy {
        sync: SyncPolicy::EveryChunk,
        ..FlushPolicy::from_options(&opts)
    };
    let mut w = ClipWriter::create_with_policy(&path, f, &opts, policy).unwrap();
    for seq in 0..10u64 {
        let (b, info) = frame(f, seq);
        w.write_raw(&b, &info).unwrap();
        // Closed after every 4th frame, synced with it.
        let closed = (seq + 1) / 4 * 4;
        assert_eq!(w.durable_frames(), closed, "after frame {seq}");
        assert_eq!(w.synced_frames(), closed, "after frame {seq}");
        // What a reader of the file sees now is at least every closed frame.
        let (n, _, _) = read_back(&path, 5).unwrap_or((0, 0, true));
        assert!(n >= closed, "after frame {seq}: {n} frames readable");
    }
    // A time limit closes the chunk in poll() even when no frame comes.
    w.set_flush_policy(FlushPolicy {
        every_frames: 0,
        every: Some(std::time::Duration::from_millis(30)),
        sync: SyncPolicy::Never,
    });
    let (b, info) = frame(f, 10);
    w.write_raw(&b, &info).unwrap();
    assert_eq!(w.durable_frames(), 8);
    w.poll().unwrap();
    assert_eq!(w.durable_frames(), 8, "not yet 30 ms old");
    std::thread::sleep(std::time::Duration::from_millis(40));
    w.poll().unwrap();
    assert_eq!(w.durable_frames(), 11);
    assert_eq!(w.synced_frames(), 8, "SyncPolicy::Never does not sync");
    w.sync().unwrap();
    assert_eq!(w.synced_frames(), 11);
    assert_eq!(w.finish().unwrap(), 11);
    assert_eq!(read_back(&path, 1).unwrap(), (11, 0, false));
}

#[test]
fn every_message_of_a_finished_clip_is_counted_per_channel() {
    // The writer's own chunk closing (by count, not by the MCAP crate's size limit) loses no
    // message of any channel: 310 frames, telemetry on every third.
    let d = scratch_dir("topics");
    let (full, _, _) = finished_and_killed(&d);
    let path = d.join("full.mcap");
    std::fs::write(&path, &full).unwrap();
    let rep = mesopic_platform::recording::inspect(&path).unwrap();
    assert_eq!(rep.channels[RAW_TOPIC], 310);
    assert_eq!(rep.channels[TELEMETRY_TOPIC], 104);
}

#[test]
fn a_damaged_record_length_is_a_report_not_an_allocation() {
    // A message length of 2^62 inside a finished chunk (found by the clip_reader fuzz target:
    // the reader used to ask for that much memory and abort): the frames before it come
    // back, the damage is reported, nothing panics.
    let d = scratch_dir("damaged");
    let (full, _, _) = finished_and_killed(&d);
    let lay = layout(&full);
    let path = d.join("damaged.mcap");
    for k in [0usize, 5, 200] {
        let mut bytes = full.clone();
        let at = lay.raw[k].0 as usize;
        bytes[at + 1..at + 9].copy_from_slice(&(1u64 << 62).to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        match read_back(&path, 1) {
            Ok((n, _, truncated)) => {
                assert_eq!(n, k as u64, "frames before the damaged record {k}");
                assert!(truncated, "the damage is reported");
            }
            Err(e) => {
                assert_eq!(k, 0, "{e}");
                assert!(matches!(e, ClipError::NoRawChannel(_)), "{e}");
            }
        }
    }
}
