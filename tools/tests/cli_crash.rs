//! A real `mesopic record` (the virtual camera, `sim:chart`) killed with SIGKILL at random
//! moments, 20 times: every file opens with `mesopic inspect` (and every fourth with `mesopic
//! process`), which recover exactly the raw frames whose bytes are complete in the file
//! (counted here by an independent walk over the MCAP records, unfinished chunk included), and
//! the official Python `mcap` reader reads the same file's complete chunks (a prefix of those
//! frames).

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// Kills per run of the test (issue 8).
const KILLS: u64 = 20;

/// SplitMix64, seeded: the kill times.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    Some(u64::from_le_bytes(b.get(at..at + 8)?.try_into().ok()?))
}

fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?))
}

/// Raw frames whose Message record is complete in `b`, by the MCAP spec: top-level records,
/// and inside uncompressed chunks (a chunk whose header is still the writer's placeholder is
/// walked up to the end of the file), the Channel records to find `/mesopic/raw`'s id and the
/// Message records on it. Also returns the raw frames in complete chunk records.
fn complete_raw_frames(b: &[u8]) -> (u64, u64) {
    let mut raw_id = None;
    let (mut frames, mut in_whole_chunks) = (0u64, 0u64);
    let mut inner = |rec: &[u8], op: u8, frames: &mut u64| match op {
        0x04 => {
            let len = u32_at(rec, 4).unwrap_or(0) as usize;
            if rec.get(8..8 + len) == Some(b"/mesopic/raw".as_slice()) {
                raw_id = Some(u16::from_le_bytes([rec[0], rec[1]]));
            }
        }
        0x05 if rec.len() >= 2 && Some(u16::from_le_bytes([rec[0], rec[1]])) == raw_id => {
            *frames += 1
        }
        _ => {}
    };
    let mut pos = 8usize;
    while let (Some(&op), Some(len)) = (b.get(pos), u64_at(b, pos + 1)) {
        let body = pos + 9;
        if op == 0x06 {
            // Chunk: 40 header bytes (empty compression string), then records.
            let data = body + 40;
            let end = match body.checked_add(len as usize) {
                Some(e) if len != u64::MAX && e <= b.len() => e,
                _ => b.len(),
            };
            let whole = len != u64::MAX && body + len as usize <= b.len();
            let mut q = data;
            let before = frames;
            while let (Some(&iop), Some(ilen)) = (b.get(q), u64_at(b, q + 1)) {
                let rec_end = q + 9 + ilen as usize;
                if ilen > (end - q) as u64 || rec_end > end {
                    break;
                }
                inner(&b[q + 9..rec_end], iop, &mut frames);
                q = rec_end;
            }
            if whole {
                in_whole_chunks += frames - before;
            }
            if !whole {
                break;
            }
        } else if op == 0x05 || op == 0x04 {
            if body + len as usize > b.len() {
                break;
            }
            inner(&b[body..body + len as usize], op, &mut frames);
        }
        match body.checked_add(len as usize) {
            Some(next) if len != u64::MAX && next <= b.len() => pos = next,
            _ => break,
        }
    }
    (frames, in_whole_chunks)
}

/// The Python reader over the file linearly: raw frames read before it stops.
fn python_frames(path: &Path) -> u64 {
    let script = r#"
import sys
try:
    from mcap.reader import NonSeekingReader
except ImportError:
    print("MISSING_MCAP_MODULE", file=sys.stderr); sys.exit(3)
n = 0
with open(sys.argv[1], "rb") as f:
    try:
        for _, channel, _ in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
            n += channel.topic == "/mesopic/raw"
    except Exception:
        pass
print(n)
"#;
    let out = Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(path)
        .output()
        .expect("python3 runs (install Python 3 and `pip install mcap`)");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !err.contains("MISSING_MCAP_MODULE"),
        "`pip install mcap` (CI installs it)"
    );
    assert!(out.status.success(), "{err}");
    String::from_utf8_lossy(&out.stdout).trim().parse().unwrap()
}

#[test]
fn a_killed_recording_opens_and_gives_back_every_whole_frame() {
    let d = common::scratch_dir("crash");
    let mut seed = 0x5EED_u64;
    let mut salvaged_runs = 0;
    for run in 0..KILLS {
        let clip = d.join(format!("killed-{run}.mcap"));
        let _ = std::fs::remove_file(&clip);
        let mut child = common::mesopic()
            .args([
                "record",
                "--source",
                "sim:chart",
                // 600 kB frames at 30 fps in real time: a chunk of 10 frames outgrows the
                // writer's 2 MiB buffer, so a kill often leaves part of an open chunk.
                "--size",
                "640x480",
                "--fps",
                "30",
                "--pace",
                "realtime",
                "--bracket",
                "0.004",
                "--frames",
                "1000000",
                "--out",
            ])
            .arg(&clip)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // Kill between 0.05 and 1.5 s in: before the first frame, mid-chunk, after flushes.
        let ms = 50 + splitmix(&mut seed) % 1450;
        std::thread::sleep(Duration::from_millis(ms));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();

        let bytes = std::fs::read(&clip).unwrap_or_default();
        let (want, in_chunks) = complete_raw_frames(&bytes);
        let path = clip.to_str().unwrap();
        let (code, out, err) = common::run(&["inspect", path, "--json"]);
        if want == 0 {
            // Killed before the first frame: a clear error or an empty report, never a panic.
            assert!(code == 0 || code == 2, "run {run} ({ms} ms): {err}");
            continue;
        }
        assert_eq!(code, 0, "run {run} ({ms} ms, {} bytes): {err}", bytes.len());
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(
            v["frames"], want,
            "run {run} ({ms} ms): inspect recovers every whole frame"
        );
        assert_eq!(
            v["recovered_from_truncation"], true,
            "run {run}: a killed clip is truncated"
        );
        if want > in_chunks {
            salvaged_runs += 1;
        }
        // The Python reader reads the complete chunks.
        assert_eq!(python_frames(&clip), in_chunks, "run {run} ({ms} ms)");
        // process gives back the same frames (a Y4M stream); every fourth run, to keep the
        // test short (it is the slow part, and inspect already read every frame).
        if run % 4 != 0 {
            let _ = std::fs::remove_file(&clip);
            continue;
        }
        let y4m = d.join(format!("killed-{run}.y4m"));
        let (code, _, err) = common::run(&["process", path, "--out", y4m.to_str().unwrap()]);
        assert_eq!(code, 0, "run {run}: {err}");
        let y = std::fs::read(&y4m).unwrap();
        let frames = y.windows(6).filter(|w| w == b"FRAME\n").count() as u64;
        assert_eq!(frames, want, "run {run}: process renders every whole frame");
        let _ = std::fs::remove_file(&y4m);
        let _ = std::fs::remove_file(&clip);
    }
    // The kill times spread over the whole recording: some land in an open chunk.
    assert!(salvaged_runs > 0, "no kill landed in an open chunk");
}
