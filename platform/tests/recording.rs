//! Clips written and read back: frames and metadata identical, truncation at known offsets
//! recovers exactly the whole frames before the cut, gaps in sequence numbers are reported,
//! bad files are clear errors.

use mesopic_pipeline::{CfaTile, FrameMeta};
use mesopic_platform::recording::schema::{RAW_TOPIC, SCENE_TOPIC};
use mesopic_platform::recording::{
    inspect, ClipError, ClipReader, ClipWriter, RecordingOptions, Telemetry,
};
use mesopic_platform::virtual_camera::scenario::{Illuminant, Scenario};
use mesopic_platform::virtual_camera::{ExposureMode, VirtualCamera, VirtualCameraConfig};
use mesopic_platform::{
    BracketEntry, BracketSchedule, ErrorKind, FrameFormat, FrameInfo, FrameSource, RawFrameBuf,
};
use std::collections::BTreeMap;

// The shared scratch folders of the tests (one per test, removed when it passes).
#[path = "../../tests/src/scratch.rs"]
mod scratch;
use scratch::scratch_dir;

fn dir() -> scratch::Scratch {
    scratch_dir("recording")
}

fn format(w: usize, h: usize) -> FrameFormat {
    FrameFormat {
        width: w,
        height: h,
        bit_depth: 12,
        black_level: 64,
        white_level: 4095,
        cfa: CfaTile::default(),
    }
}

/// A frame whose first samples are a marker (0xABC, sequence, 0xDEF) findable in the file.
fn marked_frame(f: FrameFormat, seq: u64) -> (RawFrameBuf, FrameInfo) {
    let mut b = RawFrameBuf::new(f);
    for (i, v) in b.data_mut().iter_mut().enumerate() {
        *v = ((i as u64 * 31 + seq * 7) % 4000) as u16;
    }
    b.data_mut()[..3].copy_from_slice(&[0xABC, seq as u16, 0xDEF]);
    b.set_frame_fields(f, (seq % 3) as u8).unwrap();
    let info = FrameInfo {
        meta: FrameMeta {
            sequence: seq,
            timestamp_ns: 1_000_000_000 + seq * 33_333_333,
            exposure_s: [0.001, 0.008, 0.064][(seq % 3) as usize],
            analogue_gain: 1.0 + (seq % 3) as f64,
        },
        bracket_index: (seq % 3) as u8,
        bracket_count: 3,
    };
    (b, info)
}

fn write_marked(path: &std::path::Path, f: FrameFormat, seqs: &[u64], opts: &RecordingOptions) {
    let mut w = ClipWriter::create(path, f, opts).unwrap();
    for &s in seqs {
        let (b, info) = marked_frame(f, s);
        w.write_raw(&b, &info).unwrap();
    }
    assert_eq!(w.finish().unwrap(), seqs.len() as u64);
}

fn read_all(path: &std::path::Path) -> (Vec<(Vec<u16>, FrameInfo, FrameFormat)>, ClipReader) {
    let mut r = ClipReader::open(path).unwrap();
    let mut buf = RawFrameBuf::new(r.format());
    let mut out = Vec::new();
    while let Some(info) = r.next_raw(&mut buf).unwrap() {
        out.push((buf.data().to_vec(), info, *buf.format()));
    }
    (out, r)
}

#[test]
fn virtual_camera_frames_round_trip_with_metadata_and_side_channels() {
    let d = dir();
    let path = d.join("round.mcap");
    let mut cfg = VirtualCameraConfig::new(Scenario::Chart {
        luminance_cd_m2: 20.0,
        illuminant: Illuminant::A,
    });
    cfg.width = 96;
    cfg.height = 64;
    cfg.exposure = ExposureMode::Fixed(
        BracketSchedule::new(&[
            BracketEntry {
                exposure_s: 0.002,
                gain: 1.0,
            },
            BracketEntry {
                exposure_s: 0.016,
                gain: 2.0,
            },
        ])
        .unwrap(),
    );
    let mut cam = VirtualCamera::new(cfg).unwrap();
    let mut meta = BTreeMap::new();
    meta.insert("scenario".to_string(), "chart".to_string());
    let opts = RecordingOptions {
        processed: Some((8, 4)),
        telemetry: true,
        scene: true,
        metadata: meta,
        // Small chunks and frequent flushes: several chunks in a small clip.
        chunk_size: 20_000,
        flush_every_frames: 3,
    };
    let mut w = ClipWriter::create(&path, cam.format(), &opts).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let mut sent = Vec::new();
    for i in 0..7u64 {
        let info = cam.next_frame(&mut buf).unwrap();
        w.write_raw(&buf, &info).unwrap();
        w.write_scene(cam.truth()).unwrap();
        let rgb: Vec<u8> = (0..96).map(|k| (k as u64 * 3 + i) as u8).collect();
        w.write_processed(&rgb, info.meta.timestamp_ns).unwrap();
        let t = Telemetry {
            timestamp_ns: info.meta.timestamp_ns,
            sequence: i,
            l_cones: 1.0,
            ..Telemetry::default()
        };
        w.write_telemetry(&t).unwrap();
        sent.push((buf.data().to_vec(), info, *buf.format()));
    }
    // The wrong processed size is an error, not a corrupt clip.
    assert!(w.write_processed(&[0; 5], 0).is_err());
    w.finish().unwrap();

    let (got, r) = read_all(&path);
    assert_eq!(got.len(), 7);
    for (i, (a, b)) in sent.iter().zip(&got).enumerate() {
        assert_eq!(a.0, b.0, "pixels of frame {i}");
        assert_eq!(a.1, b.1, "metadata of frame {i}");
        assert_eq!(a.2, b.2, "format of frame {i}");
    }
    // The bracket alternates and the exposures/gains come back exactly.
    assert_eq!(got[1].1.meta.exposure_s, 0.016);
    assert_eq!(got[1].1.meta.analogue_gain, 2.0);
    assert_eq!(got[1].1.bracket_index, 1);
    let rep = r.report();
    assert_eq!(rep.frames, 7);
    assert_eq!(rep.channels[RAW_TOPIC], 7);
    assert_eq!(rep.channels[SCENE_TOPIC], 7);
    assert_eq!(rep.channels["/mesopic/processed"], 7);
    assert_eq!(rep.channels["/mesopic/telemetry"], 7);
    assert_eq!(rep.exposures_s, vec![0.002, 0.016]);
    assert_eq!(rep.dropped, 0);
    assert!(rep.truncated.is_none());
    assert_eq!(rep.metadata["scenario"], "chart");
    // 7 frames at 10 fps: timestamps span 0.6 s, the clip lasts 0.7 s.
    assert!(
        (rep.duration_s() - 0.7).abs() < 1e-9,
        "{}",
        rep.duration_s()
    );
}

#[test]
fn a_clip_replays_through_the_frame_source_trait() {
    let d = dir();
    let path = d.join("replay.mcap");
    let f = format(16, 8);
    write_marked(&path, f, &[0, 1, 2], &RecordingOptions::default());
    let mut r = ClipReader::open(&path).unwrap();
    let mut buf = RawFrameBuf::new(FrameSource::format(&r));
    for seq in 0..3 {
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!(info.meta.sequence, seq);
        assert_eq!(buf.data(), marked_frame(f, seq).0.data());
    }
    let end = r.next_frame(&mut buf).unwrap_err();
    assert_eq!(mesopic_platform::Error::kind(&end), ErrorKind::EndOfStream);
    let e = r.set_exposure(0.01).unwrap_err();
    assert_eq!(mesopic_platform::Error::kind(&e), ErrorKind::Unsupported);
    assert_eq!(r.stats().delivered, 3);
    // A buffer of another size is refused with both sizes named.
    let mut r = ClipReader::open(&path).unwrap();
    let mut small = RawFrameBuf::new(format(8, 8));
    let e = r.next_raw(&mut small).unwrap_err().to_string();
    assert!(e.contains("8x8") && e.contains("16x8"), "{e}");
}

#[test]
fn gaps_in_sequence_numbers_are_counted_and_listed() {
    let d = dir();
    let path = d.join("gaps.mcap");
    write_marked(
        &path,
        format(16, 8),
        &[10, 11, 12, 15, 16, 20],
        &RecordingOptions::default(),
    );
    let rep = inspect(&path).unwrap();
    assert_eq!(rep.frames, 6);
    // 13, 14 and 17, 18, 19 are missing.
    assert_eq!(rep.dropped, 5);
    assert_eq!(rep.gaps.len(), 2);
    assert_eq!((rep.gaps[0].after, rep.gaps[0].missing), (12, 2));
    assert_eq!((rep.gaps[1].after, rep.gaps[1].missing), (16, 3));
    assert_eq!(rep.sequence_range, Some((10, 20)));
}

/// Positions of each frame's marker (first sample) in the file bytes.
fn marker_offsets(bytes: &[u8], n: u64) -> Vec<usize> {
    (0..n)
        .map(|seq| {
            let mut pat = Vec::new();
            for v in [0xABCu16, seq as u16, 0xDEF] {
                pat.extend_from_slice(&v.to_le_bytes());
            }
            let hits: Vec<usize> = bytes
                .windows(pat.len())
                .enumerate()
                .filter(|(_, w)| *w == pat.as_slice())
                .map(|(i, _)| i)
                .collect();
            assert_eq!(hits.len(), 1, "marker of frame {seq}");
            hits[0]
        })
        .collect()
}

#[test]
fn truncated_clips_give_back_exactly_the_whole_frames_before_the_cut() {
    let d = dir();
    let path = d.join("full.mcap");
    let f = format(32, 16);
    let n = 12u64;
    // Several frames per chunk and flushes every 5: cuts land inside chunks, between chunks
    // and in the summary.
    let opts = RecordingOptions {
        chunk_size: 3000,
        flush_every_frames: 5,
        ..RecordingOptions::default()
    };
    write_marked(&path, f, &(0..n).collect::<Vec<_>>(), &opts);
    let bytes = std::fs::read(&path).unwrap();
    let marks = marker_offsets(&bytes, n);
    let frame_bytes = 2 * 32 * 16;
    let cut_path = d.join("cut.mcap");
    // (cut offset, whole frames before it), worked out from the layout: a frame's record
    // ends with its samples (then the CFA string: 4 + 19 + 1 bytes after 4-byte alignment).
    let tail = 4 + 20; // length + "PGPR/GPRP/PBPG/BPGP\0"
    let mut cases = vec![(8 + 1, 0u64), (marks[0] + 10, 0)];
    for k in [0usize, 3, 4, 5, 9, 11] {
        let end_k = marks[k] + frame_bytes + tail;
        cases.push((end_k - 1, k as u64));
        cases.push((end_k, k as u64 + 1));
        cases.push((marks[k] + frame_bytes / 2, k as u64));
    }
    // Cut in the summary section (after every frame) and just before the end magic.
    cases.push((bytes.len() - 30, n));
    cases.push((bytes.len() - 1, n));
    for (cut, want) in cases {
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        let mut r = match ClipReader::open(&cut_path) {
            Ok(r) => r,
            Err(e) => {
                // A cut before the raw channel record: nothing to recover, a clear error.
                assert_eq!(want, 0, "cut {cut}: {e}");
                assert!(matches!(e, ClipError::NoRawChannel(_)), "{e}");
                assert!(e.to_string().contains("cut short"), "{e}");
                continue;
            }
        };
        let mut buf = RawFrameBuf::new(r.format());
        let mut k = 0;
        while let Some(info) = r.next_raw(&mut buf).unwrap() {
            assert_eq!(info.meta.sequence, k);
            assert_eq!(
                buf.data(),
                marked_frame(f, k).0.data(),
                "cut {cut} frame {k}"
            );
            k += 1;
        }
        assert_eq!(k, want, "cut at {cut} of {}", bytes.len());
        assert_eq!(r.report().frames, want);
        assert!(r.report().truncated.is_some(), "cut {cut} must be reported");
    }
    // The whole file is not truncated.
    let rep = inspect(&path).unwrap();
    assert_eq!(rep.frames, n);
    assert!(rep.truncated.is_none());
}

#[test]
fn files_that_are_not_clips_are_clear_errors() {
    let d = dir();
    let text = d.join("notes.mcap");
    std::fs::write(&text, "just some text, long enough to read").unwrap();
    let e = ClipReader::open(&text).err().unwrap();
    assert!(
        matches!(e, ClipError::NotMcap(_)) && e.is_bad_input(),
        "{e}"
    );
    assert!(e.to_string().contains("not an MCAP file"), "{e}");
    let empty = d.join("empty.mcap");
    std::fs::write(&empty, "").unwrap();
    assert!(matches!(
        ClipReader::open(&empty).err().unwrap(),
        ClipError::NotMcap(_)
    ));
    let missing = d.join("missing.mcap");
    assert!(matches!(
        ClipReader::open(&missing).err().unwrap(),
        ClipError::NotFound(_)
    ));
    // A valid MCAP without the raw channel (written with the mcap crate directly).
    let other = d.join("other.mcap");
    {
        let mut w = mcap::Writer::new(std::io::BufWriter::new(
            std::fs::File::create(&other).unwrap(),
        ))
        .unwrap();
        let ch = w.add_channel(0, "/imu", "json", &BTreeMap::new()).unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: 0,
                log_time: 0,
                publish_time: 0,
            },
            b"{}",
        )
        .unwrap();
        w.finish().unwrap();
    }
    let e = ClipReader::open(&other).err().unwrap();
    assert!(matches!(e, ClipError::NoRawChannel(_)), "{e}");
    assert!(e.to_string().contains("/imu"), "{e}");
    // A raw channel with no frame at all still has its format from the channel metadata.
    let empty_clip = d.join("no-frames.mcap");
    ClipWriter::create(&empty_clip, format(16, 8), &RecordingOptions::default())
        .unwrap()
        .finish()
        .unwrap();
    let rep = inspect(&empty_clip).unwrap();
    assert_eq!(
        (rep.frames, rep.format.width, rep.format.height),
        (0, 16, 8)
    );
}
