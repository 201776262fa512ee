//! The official MCAP Python reader (PyPI `mcap`) opens a clip written by [`ClipWriter`],
//! counts its messages per channel and decodes one raw frame to the same pixels and metadata.
//! If python3 or its `mcap` module is missing the test fails and says how to install it.

use mesopic_platform::recording::{ClipWriter, RecordingOptions, Telemetry};
use mesopic_platform::virtual_camera::scenario::Scenario;
use mesopic_platform::virtual_camera::{VirtualCamera, VirtualCameraConfig};
use mesopic_platform::{FrameSource, RawFrameBuf};
use std::process::Command;

// The shared scratch folders of the tests (one per test, removed when it passes).
#[path = "../../tests/src/scratch.rs"]
mod scratch;
use scratch::scratch_dir;

#[test]
fn the_python_mcap_reader_counts_channels_and_decodes_a_frame() {
    let d = scratch_dir("python");
    let clip = d.join("py.mcap");
    let mut cfg = VirtualCameraConfig::new(Scenario::Moonlight);
    cfg.width = 64;
    cfg.height = 48;
    let mut cam = VirtualCamera::new(cfg).unwrap();
    let opts = RecordingOptions {
        telemetry: true,
        scene: true,
        flush_every_frames: 2,
        ..RecordingOptions::default()
    };
    let mut w = ClipWriter::create(&clip, cam.format(), &opts).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let mut frames = Vec::new();
    for i in 0..9 {
        let info = cam.next_frame(&mut buf).unwrap();
        w.write_raw(&buf, &info).unwrap();
        w.write_scene(cam.truth()).unwrap();
        // Telemetry on every other frame: the per-channel counts must differ.
        if i % 2 == 0 {
            w.write_telemetry(&Telemetry {
                timestamp_ns: info.meta.timestamp_ns,
                sequence: info.meta.sequence,
                ..Telemetry::default()
            })
            .unwrap();
        }
        frames.push((buf.data().to_vec(), info, *buf.format()));
    }
    w.finish().unwrap();

    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/read_clip.py");
    let samples_path = d.join("frame5.u16");
    let out = match Command::new("python3")
        .arg(script)
        .arg(&clip)
        .arg("5")
        .arg(&samples_path)
        .output()
    {
        Ok(o) => o,
        Err(e) => panic!("cannot run python3 ({e}): install Python 3 and `pip install mcap`"),
    };
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("MISSING_MCAP_MODULE"),
        "python3 has no `mcap` module: run `pip install mcap` (PyPI); CI installs it. {stderr}"
    );
    assert!(out.status.success(), "read_clip.py failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["counts"]["/mesopic/raw"], 9);
    assert_eq!(v["counts"]["/mesopic/scene"], 9);
    assert_eq!(v["counts"]["/mesopic/telemetry"], 5);
    assert_eq!(v["statistics_message_count"], 23);
    assert_eq!(
        v["schemas"]["/mesopic/raw"],
        serde_json::json!(["mesopic_msgs/msg/RawFrame", "ros2msg", "cdr"])
    );
    let f = &v["frame"];
    let (data, info, format) = &frames[5];
    assert_eq!(f["sequence"], info.meta.sequence);
    assert_eq!(f["timestamp_ns"], info.meta.timestamp_ns);
    assert_eq!(f["log_time"], info.meta.timestamp_ns);
    assert_eq!(f["exposure_s"].as_f64(), Some(info.meta.exposure_s));
    assert_eq!(f["analogue_gain"].as_f64(), Some(info.meta.analogue_gain));
    assert_eq!(f["bracket_index"], info.bracket_index);
    assert_eq!(f["bracket_count"], info.bracket_count);
    assert_eq!(f["width"], 64);
    assert_eq!(f["height"], 48);
    assert_eq!(f["black_level"], format.black_level);
    assert_eq!(f["white_level"], format.white_level);
    assert_eq!(f["bit_depth"], 12);
    assert_eq!(f["cfa"], format.cfa.to_string());
    let bytes = std::fs::read(&samples_path).unwrap();
    let py: Vec<u16> = bytes
        .chunks_exact(2)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .collect();
    assert_eq!(&py, data, "Python decoded other pixels");
    // Not a trivial frame: the moonlit scene has structure.
    assert!(py.iter().max() > py.iter().min());
}
