//! The paper's Figure 8 end to end (issue 5): the `dark-room` scenario (sunlight, then a
//! candle-lit room for 40 minutes) simulated, processed by the real binary from a
//! sunlight-adapted start, and measured on the PNG frames it writes:
//!
//! - the room's mean output luminance drops at the step and recovers over minutes;
//! - in the order the model predicts: the candle-lit part of the room (seen by the cones, which
//!   settle within about 5 minutes) recovers first, the dark corners (left to the rods, which
//!   take tens of minutes) later;
//! - more of the chart's letters are legible at 40 minutes than at 5 (proxy: the difference
//!   between a letter's board and ink pixels in display luminance, above a visibility floor),
//!   and the chart brightens long after the cones have settled: the chart hangs in the room's
//!   dark alcove (`scenario::DARK_ROOM_ALCOVE_WHITE` says why there and that dark), where the
//!   rods carry most of what the viewer sees.
//!
//! Where the letters are comes from the virtual camera's own layout
//! (`virtual_camera::scene::Layout`), so the test knows which output pixels are ink and which
//! are board.

mod common;

use std::path::Path;

use common::{run, scratch_dir};
use mesopic_platform::virtual_camera::scenario::{Scenario, DARK_ROOM_STEP_S};
use mesopic_platform::virtual_camera::scene::{Layout, BOARD, FAINT_INK, GREY_INK, INK};

/// Sensor size: multiples of 4, large enough that the first letter rows are 10-20 pixels high.
const W: usize = 440;
const H: usize = 248;
/// Raw frames per clip second; with the scenario's 60x timelapse a frame every 30 s of scene.
const FPS: &str = "2";
/// Scene seconds between frames (60 / FPS).
const FRAME_S: f64 = 30.0;

/// A letter is legible when its board is brighter than its ink by at least this much display
/// luminance (1% of the display's white: the order of a display's black level plus its
/// reflections in a dim room, under which a dark board cannot be told from black ink; about
/// 25 sRGB code values above black, 2-3 around mid grey) ...
const FLOOR: f64 = 0.01;
/// ... and by at least this Michelson contrast (Weber fractions of a few percent are the
/// best a human does at photopic levels; 0.05 leaves margin for the demosaic's blur).
const MIN_CONTRAST: f64 = 0.05;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Display luminance (linear, 0..1) of every pixel of an sRGB PNG frame.
fn luminance(path: &Path) -> Vec<f64> {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    assert_eq!((img.width() as usize, img.height() as usize), (W, H));
    let lin = |c: u8| {
        let v = f64::from(c) / 255.0;
        if v <= 0.04045 {
            v / 12.92
        } else {
            ((v + 0.055) / 1.055).powf(2.4)
        }
    };
    img.pixels()
        .map(|p| 0.2126 * lin(p[0]) + 0.7152 * lin(p[1]) + 0.0722 * lin(p[2]))
        .collect()
}

/// The material under pixel (x, y) when the whole pixel is that material (its centre and
/// four points near its corners agree), else None.
fn pure_material(layout: &Layout, x: usize, y: usize) -> Option<usize> {
    let hf = H as f64;
    let at = |dx: f64, dy: f64| layout.material_at((x as f64 + dx) / hf, (y as f64 + dy) / hf);
    let m = at(0.5, 0.5);
    [(0.1, 0.1), (0.9, 0.1), (0.1, 0.9), (0.9, 0.9)]
        .iter()
        .all(|&(dx, dy)| at(dx, dy) == m)
        .then_some(m)
}

/// One letter of the chart: its pure ink pixels and the pure board pixels of its cell.
struct Letter {
    ink: Vec<usize>,
    board: Vec<usize>,
}

/// Every letter (black rows and the three contrast rows) with enough pure pixels to measure.
fn letters(layout: &Layout) -> Vec<Letter> {
    let mut cells: Vec<(f64, f64, f64)> = Vec::new();
    for r in 0..9 {
        let (ty, h, x0, n) = layout.letter_row(r);
        cells.extend((0..n).map(|i| (x0 + i as f64 * h, ty, h)));
    }
    for r in 0..3 {
        let (ty, h, x0, n, _) = layout.contrast_row(r);
        cells.extend((0..n).map(|i| (x0 + i as f64 * h, ty, h)));
    }
    let hf = H as f64;
    let mut out = Vec::new();
    for (cx, cy, h) in cells {
        let (px0, py0) = ((cx * hf).floor() as usize, (cy * hf).floor() as usize);
        let (px1, py1) = (
            (((cx + h) * hf).ceil() as usize).min(W),
            (((cy + h) * hf).ceil() as usize).min(H),
        );
        let mut l = Letter {
            ink: vec![],
            board: vec![],
        };
        for y in py0..py1 {
            for x in px0..px1 {
                match pure_material(layout, x, y) {
                    Some(m) if m == INK || m == GREY_INK || m == FAINT_INK => l.ink.push(y * W + x),
                    Some(BOARD) => l.board.push(y * W + x),
                    _ => {}
                }
            }
        }
        if l.ink.len() >= 2 && l.board.len() >= 4 {
            out.push(l);
        }
    }
    out
}

fn mean(v: &[f64], idx: &[usize]) -> f64 {
    idx.iter().map(|&i| v[i]).sum::<f64>() / idx.len().max(1) as f64
}

/// Letters whose board and ink differ above the visibility floor.
fn legible(y: &[f64], letters: &[Letter]) -> usize {
    letters
        .iter()
        .filter(|l| {
            let (b, i) = (mean(y, &l.board), mean(y, &l.ink));
            b - i >= FLOOR && (b - i) / (b + i) >= MIN_CONTRAST
        })
        .count()
}

/// The first frame time (s) from which `series` stays within 10% of its last value.
fn settled_s(series: &[f64]) -> f64 {
    let last = *series.last().unwrap();
    let k = series
        .iter()
        .rposition(|v| (v - last).abs() > 0.1 * last)
        .map_or(0, |k| k + 1);
    k as f64 * FRAME_S
}

#[test]
fn dark_room_dims_at_the_step_then_cones_recover_first_and_rods_later() {
    let d = scratch_dir("dark-room");
    let clip = d.join("dark.mcap");
    let (code, _, err) = run(&[
        "simulate",
        "--scenario",
        "dark-room",
        "--size",
        &format!("{W}x{H}"),
        "--fps",
        FPS,
        "--seed",
        "7",
        // The exposure bracket that follows the scene's known luminance: this test is about the
        // viewer, not about how fast the auto-bracket controller re-brackets a timelapse.
        "--bracket",
        "oracle",
        "--out",
        s(&clip),
    ]);
    assert_eq!(code, 0, "{err}");
    let frames = d.join("frames/");
    let (code, _, err) = run(&[
        "process",
        s(&clip),
        "--out",
        s(&frames),
        "--start",
        "adapted-to:10000",
    ]);
    assert_eq!(code, 0, "{err}");
    let mut names: Vec<_> = std::fs::read_dir(&frames)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    names.sort();
    // 60 s of sun and 40 minutes in the room, a frame every 30 s.
    assert_eq!(names.len(), 82);
    let ys: Vec<Vec<f64>> = names.iter().map(|p| luminance(p)).collect();
    let at = |t_s: f64| &ys[(t_s / FRAME_S).round() as usize];
    let whole: Vec<f64> = ys
        .iter()
        .map(|y| y.iter().sum::<f64>() / y.len() as f64)
        .collect();

    // The step at 60 s: the first frame whose whole bracket is in the room (t = 120 s) is far
    // darker than the sunlit room, and the room has recovered by 10 minutes.
    let (sun, step, later) = (whole[1], whole[4], whole[20]);
    assert!(step < 0.6 * sun, "sun {sun:.3} -> step {step:.3}");
    assert!(later > 1.5 * step, "step {step:.3} -> 10 min {later:.3}");

    // Cones first, rods later: the brightest tenth of the final frame (lit by the candle, in
    // the cones' range) settles within the cones' ~5-8 minutes; the darkest tenth (left to
    // the rods) settles minutes later.
    let last = ys.last().unwrap();
    let mut sorted = last.clone();
    sorted.sort_by(f64::total_cmp);
    let (q10, q90) = (sorted[sorted.len() / 10], sorted[sorted.len() * 9 / 10]);
    let bright: Vec<usize> = (0..last.len()).filter(|&i| last[i] >= q90).collect();
    let dark: Vec<usize> = (0..last.len()).filter(|&i| last[i] <= q10).collect();
    // From 2 minutes on: before that the bracket window still mixes sunlit exposures.
    let from = 4;
    let series = |idx: &[usize]| -> Vec<f64> { ys[from..].iter().map(|y| mean(y, idx)).collect() };
    let t_bright = settled_s(&series(&bright)) + from as f64 * FRAME_S;
    let t_dark = settled_s(&series(&dark)) + from as f64 * FRAME_S;
    assert!(
        t_bright <= 8.0 * 60.0,
        "candle-lit part settles at {t_bright} s"
    );
    assert!(
        t_dark >= t_bright + 3.0 * 60.0,
        "dark corners settle at {t_dark} s, the lit part at {t_bright} s"
    );

    // More letters legible at 40 minutes in the room than at 5. Minutes in the room count from
    // the step; the clip ends at 40 minutes, so "40" is its last frame (39.5 minutes in).
    let spec = Scenario::DarkRoom.build(W as f64 / H as f64);
    let layout = Layout::new(W as f64 / H as f64, &spec);
    let chart = letters(&layout);
    assert!(chart.len() > 40, "{} measurable letters", chart.len());
    let in_room = |minutes: f64| at(DARK_ROOM_STEP_S + 60.0 * minutes);
    let (n5, n40) = (legible(in_room(5.0), &chart), legible(last, &chart));
    // The chart's board, all letters' cells together: its display luminance after the cones
    // have settled (9 minutes in the room; the lit part settles by 8 minutes of the clip,
    // asserted above) and at the end.
    let board: Vec<usize> = chart.iter().flat_map(|l| l.board.iter().copied()).collect();
    let (b9, b40) = (mean(in_room(9.0), &board), mean(last, &board));
    eprintln!(
        "room {sun:.3} -> {step:.3} -> {later:.3}; settled: lit {t_bright} s, dark {t_dark} s; \
         legible {n5} at 5 min, {n40} at 40 min of {}; chart board {b9:.4} at 9 min, \
         {b40:.4} at 40 min",
        chart.len()
    );
    // Most of the chart is legible once the viewer has adapted (and not everything: the
    // faintest, smallest letters stay below the floor).
    assert!(2 * n40 > chart.len(), "{n40} of {} legible", chart.len());
    assert!(n40 < chart.len(), "{n40} of {} legible", chart.len());
    // More letters at 40 minutes than at 5 (Figure 8), by at least a fifth of the chart: an
    // effect of the chart's rows, not of single letters flickering across the floor with the
    // noise (the adapted frames' counts differ by 2-4 letters from frame to frame).
    assert!(
        n40 >= n5 + chart.len() / 5,
        "{n5} letters legible at 5 minutes, {n40} at 40, of {}",
        chart.len()
    );
    // And it is the rods' doing: from 9 minutes, when the cones have settled, to 40 the chart's
    // board at least triples in brightness (the rod term then carries at least two thirds of
    // it). With the cones at their floor, nothing but the rods' adaptation changes the
    // rendering of a static scene after 9 minutes.
    assert!(
        b40 >= 3.0 * b9,
        "chart board {b9:.4} at 9 minutes, {b40:.4} at 40"
    );
}
