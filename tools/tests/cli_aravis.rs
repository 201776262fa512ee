//! `mesopic run` against Aravis' fake GigE Vision camera (issue 8, hardware faults): the camera
//! is killed mid-stream and restarted; the run reports the loss, holds its last frame, reconnects
//! with backoff when the camera answers again and finishes the frames it was asked for.
//!
//! Needs the `aravis` feature and `arv-fake-gv-camera-0.8` (Debian `aravis-tools`); `.ci/backends.sh`
//! installs both and runs this test on x86_64. Aravis receives the stream on a packet socket, so
//! the test runs as root (as CI does).
#![cfg(feature = "aravis")]

mod common;

use std::io::Read;
use std::net::UdpSocket;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::mesopic;

const FAKE: &str = "arv-fake-gv-camera-0.8";

/// Frames the run is asked for: about 3 s of the fake camera's 25 Hz, so the loss lands in the
/// middle of the stream.
const FRAMES: &str = "75";

/// Longest the whole run may take (a hang is a failure, not a stuck CI job).
const RUN_TIMEOUT: Duration = Duration::from_secs(90);

struct Fake(Child);

impl Fake {
    fn start() -> Fake {
        let child = Command::new(FAKE)
            .args(["-i", "127.0.0.1"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {FAKE} (apt-get install aravis-tools): {e}"));
        // The camera listens once its GVCP port (3956) is bound: a bind of our own then fails.
        let t = Instant::now();
        while UdpSocket::bind("127.0.0.1:3956").is_ok() {
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "{FAKE} did not start"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        Fake(child)
    }
}

impl Drop for Fake {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn run_holds_through_a_lost_camera_and_reconnects_when_it_returns() {
    let fake = Fake::start();
    let mut run = mesopic()
        .args([
            "run",
            "--source",
            "aravis:127.0.0.1?size=64x48&format=Mono8&timeout-ms=500",
            "--bracket",
            "0.01,0.02,0.05",
            "--frames",
            FRAMES,
            "--display",
            "none",
            "--json",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Let it stream, then pull the camera for two seconds.
    std::thread::sleep(Duration::from_millis(1500));
    drop(fake);
    std::thread::sleep(Duration::from_secs(2));
    let _back = Fake::start();
    let t = Instant::now();
    let status = loop {
        if let Some(s) = run.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > RUN_TIMEOUT {
            let _ = run.kill();
            panic!("mesopic run did not finish within {RUN_TIMEOUT:?} of the camera's return");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let (mut out, mut err) = (String::new(), String::new());
    run.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    run.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(!err.contains("panicked"), "{err}");
    assert!(status.success(), "{status}: {err}");
    assert!(err.contains("source lost"), "{err}");
    assert!(err.contains("source back"), "{err}");
    let j: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(
        j["captured"],
        serde_json::json!(FRAMES.parse::<u64>().unwrap()),
        "{j}"
    );
    assert!(j["reconnects"].as_u64().unwrap() >= 1, "{j}");
    assert_eq!(j["ended"], "frames", "{j}");
}
