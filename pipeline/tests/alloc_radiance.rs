//! Proves the radiance stage allocates nothing per frame: a counting global allocator around
//! the system one, and 100 push + merge + LMSR calls (both the two-pass and the fused path)
//! after warm-up, serial (`threads = 1`, so rayon is never called).

use mesopic_pipeline::alloc_count::{thread_allocations, CountingAllocator};
use mesopic_pipeline::color::{ColorTransform, Mat4};
use mesopic_pipeline::radiance::{ExposureWindow, HdrMerger, Response};
use mesopic_pipeline::{FrameMeta, Plane, Rgbp};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn push_merge_and_lmsr_allocate_nothing_after_warm_up() {
    // 300 x 20: more than one 256-pixel chunk per row. Why 4095: a 12-bit sensor.
    let (w, h, max_dn) = (300, 20, 4095u16);
    let exposures = [0.001, 0.008, 0.064];
    let frames: Vec<Rgbp<u16>> = (0..3u16)
        .map(|k| {
            let mut f = Rgbp::new(w, h);
            for (c, p) in f.planes.iter_mut().enumerate() {
                for (i, v) in p.data_mut().iter_mut().enumerate() {
                    *v = ((i * 37 + c * 11 + k as usize * 1000) % (max_dn as usize + 1)) as u16;
                }
            }
            f
        })
        .collect();
    let mut window = ExposureWindow::new(w, h, 3).unwrap();
    let linear = Response::linear(max_dn).unwrap();
    let lut = Response::from_luts(
        max_dn,
        std::array::from_fn(|_| (0..=max_dn).map(|z| f32::from(z).powf(1.1)).collect()),
    )
    .unwrap();
    let merger = HdrMerger::new(1).unwrap();
    let transform = ColorTransform::new(Mat4::PAPER_A, 0.5).unwrap();
    let mut rgbp = Rgbp::new(w, h);
    let mut lmsr = Rgbp::new(w, h);
    let mut y = Plane::new(w, h);
    let mut mask = Plane::new(w, h);
    let mut spare = Rgbp::new(w, h);

    let mut step = |n: u64| {
        let k = (n % 3) as usize;
        let meta = FrameMeta {
            sequence: n,
            timestamp_ns: n * 16_000_000,
            exposure_s: exposures[k],
            analogue_gain: 1.0,
        };
        if n.is_multiple_of(2) {
            window.push(&frames[k], meta).unwrap();
        } else {
            for (d, s) in spare.planes.iter_mut().zip(&frames[k].planes) {
                d.data_mut().copy_from_slice(s.data());
            }
            window.push_swap(&mut spare, meta).unwrap();
        }
        let response = if n % 4 < 2 { &linear } else { &lut };
        merger
            .merge(&window, response, &mut rgbp, &mut mask)
            .unwrap();
        transform.apply(&rgbp, &mut lmsr, &mut y).unwrap();
        merger
            .merge_lmsr(&window, response, &transform, &mut lmsr, &mut y, &mut mask)
            .unwrap();
        mask.data()[0]
    };
    for n in 0..6 {
        step(n);
    }
    let before = thread_allocations();
    let mut sink = 0u32;
    for n in 6..106 {
        sink += u32::from(step(n));
    }
    let after = thread_allocations();
    assert_eq!(after - before, 0, "allocations in 100 frames (sink {sink})");
    assert!(
        rgbp.planes[3].data().iter().any(|&v| v > 0.0),
        "the merge did run"
    );
}
