//! The generated scene of the whole-frame benchmark (`benches/frame.rs`) and the 100-frame
//! allocation test (`tests/alloc_frame.rs`): a deterministic textured RGBP mosaic filmed
//! with a cycling bracket, and the pipeline that runs it.
//!
//! The scene spans three decades of radiance left to right, with a 6x4 grid of coloured
//! patches, a fine sinusoidal texture (detail for the demosaicer's ratio restore and the
//! tone mapper's detail layer) and 3% deterministic noise. The bracket's exposures are two
//! stops apart from [`SHORTEST_S`]: the shortest keeps the brightest pixels just under
//! saturation, the longest clips the bright half, so the merge mixes every case.

#![allow(dead_code)] // each includer uses its own subset

use mesopic_pipeline::color::{ColorTransform, Mat4};
use mesopic_pipeline::pipeline::{Pipeline, PipelineSettings, SensorParams, StartState};
use mesopic_pipeline::radiance::Response;
use mesopic_pipeline::render::DisplayParams;
use mesopic_pipeline::{CfaTile, Channel, FrameMeta, MosaicView};

/// A 12-bit sensor: the Kodak TRUESENSE's bit depth.
pub const BIT_DEPTH: u8 = 12;
/// Black level, DN: a typical machine-vision pedestal for 12 bits.
pub const BLACK: u16 = 64;
/// White level, DN: the 12-bit full scale.
pub const WHITE: u16 = 4095;
/// Shortest exposure of the bracket, s (the brightest point reaches ~3000 DN).
pub const SHORTEST_S: f64 = 0.002;
/// Ratio between neighbouring exposures: two stops.
pub const STEP: f64 = 4.0;
/// Brightest signal rate, DN/s: 3000 DN in [`SHORTEST_S`].
const PEAK_DN_PER_S: f64 = 3000.0 / SHORTEST_S;
/// Decades of radiance across the frame (a dim room with a bright window's worth of range).
const DECADES: f64 = 3.0;
/// DN/s to model units: the peak is ~150 cd/m^2, the darkest ~0.15 (photopic to mesopic).
const SCALE: f32 = 1e-4;
/// Sensor frame interval, ns: 30 fps, output at sensor rate.
pub const INTERVAL_NS: u64 = 33_333_333;

/// One raw mosaic per bracket entry.
pub struct Scene {
    pub width: usize,
    pub height: usize,
    pub raws: Vec<Vec<u16>>,
    pub exposures_s: Vec<f64>,
}

impl Scene {
    /// The scene filmed with an `n`-exposure bracket.
    pub fn new(width: usize, height: usize, n: usize) -> Scene {
        let tile = CfaTile::default();
        let exposures_s: Vec<f64> = (0..n).map(|k| SHORTEST_S * STEP.powi(k as i32)).collect();
        // Colour factors of the 24 patches (R, G, B, P): a fixed spread of hues.
        let patch = |i: usize| -> [f64; 4] {
            let a = i as f64 * 0.9;
            [
                0.6 + 0.4 * a.sin(),
                0.6 + 0.4 * (a + 2.1).sin(),
                0.6 + 0.4 * (a + 4.2).sin(),
                0.9,
            ]
        };
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let rate: Vec<f64> = (0..width * height)
            .map(|i| {
                let (x, y) = (i % width, i / width);
                let (u, v) = (x as f64 / width as f64, y as f64 / height as f64);
                let base = PEAK_DN_PER_S * 10f64.powf(DECADES * (u - 1.0));
                let texture = 1.0 + 0.4 * (x as f64 / 3.1).sin() * (y as f64 / 4.7).sin();
                let (px, py) = ((u * 6.0) as usize, (v * 4.0) as usize);
                let c = match tile.channel_at(x, y) {
                    Channel::R => 0,
                    Channel::G => 1,
                    Channel::B => 2,
                    Channel::P => 3,
                };
                let colour = patch(py * 6 + px)[c];
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                let noise = 1.0 + 0.03 * ((rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0;
                base * texture * colour * noise / 1.4
            })
            .collect();
        let raws = exposures_s
            .iter()
            .map(|&t| {
                rate.iter()
                    .map(|&r| (f64::from(BLACK) + r * t).round().min(f64::from(WHITE)) as u16)
                    .collect()
            })
            .collect();
        Scene {
            width,
            height,
            raws,
            exposures_s,
        }
    }

    /// The view of frame `i` (the bracket cycles: exposure `i % n`).
    pub fn view(&self, i: u64) -> MosaicView<'_> {
        let k = i as usize % self.raws.len();
        MosaicView::new(
            &self.raws[k],
            self.width,
            self.height,
            self.width,
            BIT_DEPTH,
            BLACK,
            WHITE,
        )
        .expect("the scene's mosaics match their geometry")
    }

    /// The metadata of frame `i`: 30 fps, the cycling bracket.
    pub fn meta(&self, i: u64) -> FrameMeta {
        FrameMeta {
            sequence: i,
            timestamp_ns: i * INTERVAL_NS,
            exposure_s: self.exposures_s[i as usize % self.exposures_s.len()],
            analogue_gain: 1.0,
        }
    }

    /// A pipeline for this scene with `threads` threads, the viewer adapted to daylight (so
    /// it keeps adapting: both renderings and kappa run every frame), stage timing on.
    pub fn pipeline(&self, threads: usize) -> Pipeline {
        let sensor = SensorParams {
            response: Response::linear(WHITE - BLACK).unwrap(),
            color: ColorTransform::new(Mat4::PAPER_A, SCALE).unwrap(),
        };
        let settings = PipelineSettings {
            threads,
            exposures: self.raws.len(),
            start: StartState::AdaptedTo { y: 1e4, r: None },
            measure_stages: true,
            ..PipelineSettings::default()
        };
        Pipeline::new(
            self.width,
            self.height,
            CfaTile::default(),
            sensor,
            DisplayParams::default(),
            settings,
        )
        .unwrap()
    }
}
