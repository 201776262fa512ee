//! The Aravis backend against Aravis' own fake GigE Vision camera (`arv-fake-gv-camera-0.8`,
//! Debian `aravis-tools`), started by each test as a child process on the loopback interface and
//! killed when the test ends.
//!
//! The fake camera draws a diagonal ramp whose brightness depends on the exposure register:
//! pixel (x, y) of frame `id` is `floor(((x + y + id) mod 255) * s)` clipped to 255, with
//! `s = 1 + gain + log10(exposure_us / 10000)`. So each frame's content tells which exposure it
//! was really taken with, and the tests check the exposure the backend reports against it.
//!
//! Tests take a lock (one fake camera on 127.0.0.1:3956 at a time), and the whole file is
//! compiled only with the `aravis` feature.

#![cfg(feature = "aravis")]

use mesopic_platform::backends::aravis::{probe, AravisCamera, AravisConfig, Backoff};
use mesopic_platform::{
    BracketEntry, BracketSchedule, Error, ErrorKind, FrameSource, RawFrameBuf, SourceError,
};
use std::net::Ipv4Addr;
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// The fake camera's program (Debian aravis-tools).
const FAKE: &str = "arv-fake-gv-camera-0.8";
/// Loopback address the fake camera listens on.
const ADDRESS: &str = "127.0.0.1";
/// Frame size of the tests: 4x4 CFA tiles, small enough for a handful of GVSP packets.
const W: usize = 64;
const H: usize = 48;
/// The cycling bracket: 10, 20 and 50 ms give fake-camera ramp slopes 1.0, 1.30 and 1.70,
/// easy to tell apart in the pixels.
const BRACKET_S: [f64; 3] = [0.010, 0.020, 0.050];
/// How long a started fake camera may take to answer (it loads its GenICam XML first).
const START_TIMEOUT: Duration = Duration::from_secs(10);

/// Counts the allocations of the current thread (the per-frame path must make none).
struct CountingAlloc;

thread_local! {
    static ALLOCS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the counter is a const-initialised thread-local
// Cell, which itself never allocates.
unsafe impl std::alloc::GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, l: std::alloc::Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        unsafe { std::alloc::System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(p, l) }
    }
}

#[global_allocator]
static COUNTING: CountingAlloc = CountingAlloc;

fn allocations() -> u64 {
    ALLOCS.with(|c| c.get())
}

/// One fake camera at a time: they all listen on the same GVCP port.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

/// A running fake camera, killed on drop.
struct FakeCamera {
    child: Child,
}

impl FakeCamera {
    /// Starts the fake camera (`extra` arguments, e.g. `-r 50` for 5% packet loss) and waits until
    /// it answers a GVCP discovery.
    fn start(extra: &[&str]) -> FakeCamera {
        let child = Command::new(FAKE)
            .args(["-i", ADDRESS])
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {FAKE} (apt-get install aravis-tools): {e}"));
        let cam = FakeCamera { child };
        let t = Instant::now();
        while probe(Ipv4Addr::LOCALHOST).is_err() {
            assert!(
                t.elapsed() < START_TIMEOUT,
                "{FAKE} did not answer within {START_TIMEOUT:?}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        cam
    }

    fn kill(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for FakeCamera {
    fn drop(&mut self) {
        self.stop();
    }
}

fn bracket() -> BracketSchedule {
    let e: Vec<BracketEntry> = BRACKET_S
        .iter()
        .map(|&exposure_s| BracketEntry {
            exposure_s,
            gain: 1.0,
        })
        .collect();
    BracketSchedule::new(&e).unwrap()
}

fn config() -> AravisConfig {
    AravisConfig {
        size: Some((W, H)),
        pixel_format: Some("Mono8".into()),
        // The fake camera cannot resend packets.
        packet_resend: false,
        bracket: bracket(),
        ..AravisConfig::new(ADDRESS)
    }
}

/// The fake camera's ramp for frame id `id` at `exposure_us` and raw gain 0.
fn ramp(id: u64, exposure_us: f64, x: usize, y: usize) -> u16 {
    let s = 1.0 + (exposure_us / 10000.0).log10();
    let v = ((x as u64 + y as u64 + id) % 255) as f64 * s;
    v.clamp(0.0, 255.0) as u16
}

/// The exposure (among `candidates`, seconds) whose ramp reproduces `data` exactly for some
/// frame id, if any.
fn exposure_of(data: &[u16], candidates: &[f64]) -> Option<f64> {
    candidates.iter().copied().find(|&e| {
        (0..255u64)
            .any(|id| (0..H).all(|y| (0..W).all(|x| data[y * W + x] == ramp(id, e * 1e6, x, y))))
    })
}

/// Reads frames until `n` good ones arrived (at most `limit` attempts), checking each.
fn capture(
    cam: &mut AravisCamera,
    buf: &mut RawFrameBuf,
    n: usize,
    limit: usize,
) -> (Vec<(u64, u8, f64)>, usize) {
    let mut good = Vec::new();
    let mut skipped = 0;
    for _ in 0..limit {
        match cam.next_frame(buf) {
            Ok(info) => {
                let e = info.meta.exposure_s;
                assert_eq!(info.bracket_count, 3);
                assert_eq!(info.bracket_index as u64, info.meta.sequence % 3);
                assert!(
                    (e - BRACKET_S[info.bracket_index as usize]).abs() < 1e-9,
                    "{e}"
                );
                assert_eq!(info.meta.analogue_gain, 1.0);
                // The pixels say the frame was exposed for what FrameInfo says.
                assert_eq!(
                    exposure_of(buf.data(), &BRACKET_S),
                    Some(e),
                    "frame {} content does not match its reported exposure {e} s",
                    info.meta.sequence
                );
                assert_eq!((buf.width(), buf.height(), buf.bit_depth()), (W, H, 8));
                assert_eq!(buf.bracket_index(), info.bracket_index);
                good.push((info.meta.sequence, info.bracket_index, e));
                if good.len() == n {
                    break;
                }
            }
            Err(e) if e.kind() == ErrorKind::FrameIncomplete || e.kind() == ErrorKind::Timeout => {
                skipped += 1
            }
            Err(e) => panic!("unexpected error: {e} ({:?})", e.kind()),
        }
    }
    (good, skipped)
}

#[test]
fn captures_a_cycling_bracket_of_the_requested_size() {
    let _lock = serial();
    let _fake = FakeCamera::start(&[]);
    let mut cam = AravisCamera::open(config()).unwrap();
    let f = cam.format();
    assert_eq!(
        (f.width, f.height, f.bit_depth, f.white_level),
        (W, H, 8, 255)
    );
    assert_eq!(cam.pixel_layout().name, "Mono8");
    let mut buf = RawFrameBuf::new(f);
    let n = 12;
    let (good, skipped) = capture(&mut cam, &mut buf, n, n);
    assert_eq!(skipped, 0, "no loss on a clean loopback link");
    let seqs: Vec<u64> = good.iter().map(|g| g.0).collect();
    assert_eq!(seqs, (0..n as u64).collect::<Vec<_>>());
    let exps: Vec<f64> = good.iter().map(|g| g.2).collect();
    let expected: Vec<f64> = (0..n).map(|i| BRACKET_S[i % 3]).collect();
    assert_eq!(exps, expected);
    let s = cam.stats();
    assert_eq!((s.delivered, s.incomplete, s.dropped), (n as u64, 0, 0));
    assert_eq!(s.last_sequence, Some(n as u64 - 1));
    assert!(s.transport_completed >= n as u64, "{s:?}");
    assert_eq!((s.transport_failed, s.missing_packets), (0, 0), "{s:?}");

    // A new fixed exposure applies from the next frame on.
    cam.set_exposure(0.02).unwrap();
    let info = cam.next_frame(&mut buf).unwrap();
    assert_eq!(info.meta.exposure_s, 0.02);
    assert_eq!(info.bracket_count, 1);
    assert_eq!(exposure_of(buf.data(), &BRACKET_S), Some(0.02));
    // The fake camera has no dB gain: other gains are refused, the stream goes on.
    let e = cam.set_gain(2.0).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Unsupported);
    assert!(e.to_string().contains("gain 2"), "{e}");
    assert!(cam.next_frame(&mut buf).is_ok());
}

#[test]
fn mono16_and_the_packet_size_are_what_was_asked() {
    let _lock = serial();
    let _fake = FakeCamera::start(&[]);
    let c = AravisConfig {
        pixel_format: Some("Mono16".into()),
        size: Some((128, 96)),
        packet_size: 4000,
        ..config()
    };
    let mut cam = AravisCamera::open(c).unwrap();
    let f = cam.format();
    assert_eq!(
        (f.width, f.height, f.bit_depth, f.white_level),
        (128, 96, 16, 65535)
    );
    let mut buf = RawFrameBuf::new(f);
    for i in 0..4u64 {
        let info = cam.next_frame(&mut buf).unwrap();
        assert_eq!(info.meta.sequence, i);
        assert_eq!(info.meta.exposure_s, BRACKET_S[i as usize % 3]);
    }
    // A buffer of another size is refused with a message naming both sizes.
    let mut small = RawFrameBuf::new(mesopic_platform::FrameFormat { width: 64, ..f });
    let e = cam.next_frame(&mut small).unwrap_err();
    assert!(
        e.to_string().contains("64x96") && e.to_string().contains("128x96"),
        "{e}"
    );
    // A pixel format the camera does not offer, and one without panchromatic sites.
    drop(cam);
    let e = AravisCamera::open(AravisConfig {
        pixel_format: Some("Mono12".into()),
        ..config()
    })
    .err()
    .expect("Mono12 is not offered");
    assert!(
        e.to_string().contains("does not offer pixel format Mono12"),
        "{e}"
    );
    assert!(
        e.to_string().contains("Mono16"),
        "the message lists the offered formats: {e}"
    );
}

#[test]
fn packet_loss_frames_are_counted_and_skipped_and_good_frames_still_arrive() {
    let _lock = serial();
    // 50 lost packets per thousand.
    let _fake = FakeCamera::start(&["-r", "50"]);
    // Small packets: a 64x48 frame is 6 payload packets + leader + trailer, so ~1/3 of the
    // frames lose one.
    let c = AravisConfig {
        packet_size: 576,
        timeout: Duration::from_millis(400),
        ..config()
    };
    let mut cam = AravisCamera::open(c).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let n = 20;
    let (good, skipped) = capture(&mut cam, &mut buf, n, 200);
    assert_eq!(good.len(), n, "{n} good frames within 200 tries");
    let s = cam.stats();
    eprintln!("packet loss: {s:?}, skipped {skipped}");
    assert!(skipped > 0, "5% packet loss damages some frames: {s:?}");
    assert_eq!(s.incomplete + s.dropped, skipped as u64, "{s:?}");
    assert!(s.missing_packets > 0, "{s:?}");
    assert_eq!(s.delivered, n as u64);
    // Sequence numbers count triggers: the skipped frames are the gaps.
    let last = good.last().unwrap().0;
    assert_eq!(last + 1, (n + skipped) as u64);
    assert!(good.windows(2).all(|w| w[0].0 < w[1].0));
}

#[test]
fn a_killed_camera_is_device_lost_and_reconnect_works_when_it_returns() {
    let _lock = serial();
    let fake = FakeCamera::start(&[]);
    let mut cam = AravisCamera::open(AravisConfig {
        timeout: Duration::from_millis(500),
        ..config()
    })
    .unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let (good, _) = capture(&mut cam, &mut buf, 3, 3);
    assert_eq!(good.len(), 3);
    fake.kill();
    let t = Instant::now();
    let e = cam.next_frame(&mut buf).unwrap_err();
    eprintln!("lost after {:?}: {e}", t.elapsed());
    assert_eq!(e.kind(), ErrorKind::DeviceLost, "{e}");
    assert!(e.to_string().contains("stopped answering"), "{e}");
    assert!(!cam.is_connected());
    assert!(t.elapsed() < Duration::from_secs(10), "{:?}", t.elapsed());
    // While it is gone, reconnecting fails quickly and says why.
    let t = Instant::now();
    let e: SourceError = cam.reconnect().unwrap_err();
    assert_eq!(e.kind(), ErrorKind::DeviceLost);
    assert!(e.to_string().contains("127.0.0.1"), "{e}");
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    // It comes back: reconnect with backoff, then the stream goes on where it was.
    let _fake = FakeCamera::start(&[]);
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(1));
    let t = Instant::now();
    loop {
        match cam.reconnect() {
            Ok(()) => break,
            Err(e) => {
                assert!(t.elapsed() < Duration::from_secs(15), "reconnect: {e}");
                std::thread::sleep(backoff.next_delay());
            }
        }
    }
    assert!(cam.is_connected());
    let (good, _) = capture(&mut cam, &mut buf, 3, 6);
    assert_eq!(good.len(), 3);
    // Sequence numbers and the bracket carry on after the loss: the exposure write that found
    // the camera gone came before its trigger, so frame 3 is the first after the return.
    let seqs: Vec<(u64, u8)> = good.iter().map(|g| (g.0, g.1)).collect();
    assert_eq!(seqs, [(3, 0), (4, 1), (5, 2)]);
    assert_eq!(cam.stats().delivered, 6);
}

#[test]
fn an_unreachable_address_fails_quickly_with_a_clear_error() {
    // No fake camera at these loopback addresses (no lock needed: nothing listens there).
    for addr in ["127.0.0.77", "127.0.0.78?size=64x48"] {
        let t = Instant::now();
        let c = AravisConfig::parse(addr).unwrap();
        let e = AravisCamera::open(c).err().expect("nothing answers there");
        assert_eq!(e.kind(), ErrorKind::DeviceLost, "{e}");
        assert!(e.to_string().contains("no GigE Vision camera"), "{e}");
        assert!(
            e.to_string().contains(addr.split('?').next().unwrap()),
            "{e}"
        );
        assert!(
            t.elapsed() < Duration::from_secs(2),
            "took {:?}",
            t.elapsed()
        );
    }
}

#[test]
fn frames_after_the_first_cycle_allocate_nothing() {
    let _lock = serial();
    let _fake = FakeCamera::start(&[]);
    let mut cam = AravisCamera::open(config()).unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    // The first cycle reads each exposure back once.
    for _ in 0..3 {
        cam.next_frame(&mut buf).unwrap();
    }
    let before = allocations();
    let mut sum = 0u64;
    for _ in 0..6 {
        let info = cam.next_frame(&mut buf).unwrap();
        sum += info.meta.sequence;
    }
    assert_eq!(allocations() - before, 0, "allocations in 6 frames");
    assert_eq!(sum, (3..9).sum::<u64>());
}

#[test]
fn no_frame_in_time_is_a_timeout_while_the_camera_answers() {
    let _lock = serial();
    let _fake = FakeCamera::start(&[]);
    // The fake camera only looks for a trigger every 40 ms: 1 ms beyond the exposure is too
    // short for most triggers.
    let mut cam = AravisCamera::open(AravisConfig {
        timeout: Duration::from_millis(1),
        ..config()
    })
    .unwrap();
    let mut buf = RawFrameBuf::new(cam.format());
    let mut timeouts = 0;
    for _ in 0..10 {
        match cam.next_frame(&mut buf) {
            Ok(_) => {}
            Err(e) => {
                assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
                assert!(e.to_string().contains("still answers"), "{e}");
                timeouts += 1;
            }
        }
    }
    assert!(timeouts > 0);
    assert!(cam.is_connected());
    assert_eq!(cam.stats().dropped, timeouts);
    // With a sane timeout the stream goes on, and late frames of the timed-out triggers are
    // not taken for new ones: each frame's pixels match its reported exposure.
    cam.set_timeout(Duration::from_secs(1)).unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let (good, skipped) = capture(&mut cam, &mut buf, 6, 6);
    assert_eq!((good.len(), skipped), (6, 0));
}

#[test]
fn a_silent_host_fails_after_the_probe_budget_not_aravis_retries() {
    // A socket that takes the packets on the GVCP port and never answers (no lock needed: no
    // fake camera uses this address).
    let silent = std::net::UdpSocket::bind(("127.0.0.79", 3956)).unwrap();
    let t = Instant::now();
    let e = AravisCamera::open(AravisConfig::new("127.0.0.79"))
        .err()
        .expect("a silent host is no camera");
    let took = t.elapsed();
    assert_eq!(e.kind(), ErrorKind::DeviceLost, "{e}");
    assert!(
        e.to_string().contains("answered at 127.0.0.79:3956 within"),
        "{e}"
    );
    assert!(
        took >= Duration::from_millis(900) && took < Duration::from_millis(1800),
        "took {took:?}"
    );
    // What reached it was a GVCP discovery command: key 0x42, command 0x0002, no payload.
    let mut packet = [0u8; 64];
    let (n, _) = silent.recv_from(&mut packet).unwrap();
    assert_eq!((n, packet[0], packet[2], packet[3]), (8, 0x42, 0x00, 0x02));
}
