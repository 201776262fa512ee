//! `mesopic still`: a bracket of raw stills (`--raw FILE@SECONDS`, one per exposure) through
//! the whole pipeline to one PNG, as a viewer in a given adaptation state would see the scene
//! (cli.md). By default the viewer is fully adapted to the scene's own goal (kappa = 1);
//! `--adapted-to CD[:R]` or `--state CONES,RODS` start elsewhere, and the still is then
//! rendered with the video rule (Eq. 25-26) at that state, as the first frame of a video.
//!
//! `--json` prints `{"l_cones", "l_rods", "goal_cones", "goal_rods", "saturated_pixels",
//! "width", "height", ...}` on stdout; `--dump-rgbp` / `--dump-lmsr` write the merged,
//! calibrated planes (EXR float32 or 16-bit TIFF). Bad input is one line on stderr and exit
//! code 2 (see [`CmdError`]).

use std::path::{Path, PathBuf};

use clap::Args;
use mesopic_calibration::Calibration;
use mesopic_pipeline::pipeline::{Pipeline, PipelineSettings, StartState};
use mesopic_pipeline::render::{MesopicCompression, Mode, RenderSettings, ToneMapKind};
use mesopic_pipeline::{FrameMeta, MosaicView, Rgbp};

use super::adaptation::parse_field;
use crate::error::CmdError;
use crate::io::{four, raw};
use crate::setup::{display_params, parse_state, pupil, sensor_params};

/// Arguments of `mesopic still`.
#[derive(Debug, Clone, Args)]
#[command(
    after_help = "Examples:\n  mesopic still --raw short.png@0.001 --raw long.png@0.016 --out view.png\n  \
    mesopic still --raw night.pgm@2 --out night.png --adapted-to 1000 --json\n  \
    mesopic still --raw a.png@0.01 --out cones.png --mode photopic --dump-lmsr a-lmsr.exr"
)]
pub struct StillArgs {
    /// One exposure of the bracket: a raw still (16-bit PNG, 16-bit TIFF or P5 PGM holding the
    /// sensor mosaic) and its exposure time in seconds, FILE@SECONDS. Repeat for every
    /// exposure (distinct times, same size); they are merged into one radiance map.
    #[arg(long = "raw", value_name = "FILE@S", required = true)]
    pub raws: Vec<String>,
    /// The rendered image, 8-bit RGB PNG.
    #[arg(long, value_name = "OUT.png")]
    pub out: PathBuf,
    /// Calibration TOML (sensor, display, viewer); sections it lacks come from the shipped
    /// default (Kodak TRUESENSE sensor + Apple Cinema HD display).
    #[arg(long, value_name = "C.toml")]
    pub calibration: Option<PathBuf>,
    /// The viewer is fully adapted to a uniform field of CD cd/m^2 (":R" adds its scotopic
    /// luminance; default R = 2.465 CD, D65). Default: adapted to this scene.
    #[arg(
        long,
        value_name = "CD[:R]",
        conflicts_with = "state",
        allow_hyphen_values = true
    )]
    pub adapted_to: Option<String>,
    /// The viewer's thresholds: cones in cd/m^2, rods in scotopic cd/m^2.
    #[arg(long, value_name = "CONES,RODS", allow_hyphen_values = true)]
    pub state: Option<String>,
    /// full: cones and rods (the model); photopic: cones only; scotopic: rods only.
    #[arg(long, default_value = "full", value_name = "MODE")]
    pub mode: String,
    /// Tone mapping (hdrToLdr): durand (Durand & Dorsey 2002, bilateral, the default),
    /// reinhard (global, Reinhard et al. 2002), none (cd/m^2 1:1 up to the display's peak).
    #[arg(long, default_value = "durand", value_name = "TONEMAP")]
    pub tonemap: String,
    /// The paper's "compress mesopic and scotopic values as done in Kirk et al." (section
    /// 6.1): off (the default), dim (the image dims by 0.25 decade per decade of adaptation
    /// below 3 cd/m^2), or dim:PHOTOPIC_CD:EXPONENT.
    #[arg(
        long,
        default_value = "off",
        value_name = "off|dim[:PHOTOPIC_CD:EXPONENT]"
    )]
    pub mesopic_compression: MesopicCompression,
    /// Also write the merged RGBP radiance (absolute units: the calibration's scale applied),
    /// .exr float32 (channels R,G,B,A = R,G,B,P) or .tiff 16-bit.
    #[arg(long, value_name = "X.exr")]
    pub dump_rgbp: Option<PathBuf>,
    /// Also write the calibrated LMSR (L, M, S in cd/m^2-like units, R in scotopic cd/m^2),
    /// .exr float32 (channels R,G,B,A = L,M,S,R) or .tiff 16-bit.
    #[arg(long, value_name = "X.exr")]
    pub dump_lmsr: Option<PathBuf>,
    /// Print the adaptation state, goal thresholds and saturated count as one JSON object on
    /// stdout.
    #[arg(long)]
    pub json: bool,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

fn png_out(path: &Path) -> Result<(), CmdError> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("png") => Ok(()),
        _ => Err(CmdError::Usage(format!(
            "--out {}: the rendered image is a PNG; the name must end in .png",
            path.display()
        ))),
    }
}

pub fn run(args: &StillArgs) -> Result<(), CmdError> {
    let usage = CmdError::Usage;
    let mode: Mode = args
        .mode
        .parse()
        .map_err(|e| usage(format!("--mode: {e}")))?;
    let tonemap: ToneMapKind = args
        .tonemap
        .parse()
        .map_err(|e| usage(format!("--tonemap: {e}")))?;
    png_out(&args.out)?;
    for p in [&args.dump_rgbp, &args.dump_lmsr].into_iter().flatten() {
        four::FourFormat::of(p)?;
    }
    let start = match (&args.adapted_to, &args.state) {
        (Some(a), _) => {
            let f = parse_field("--adapted-to", a)?;
            StartState::AdaptedTo { y: f.y, r: f.r }
        }
        (None, Some(s)) => StartState::Explicit(parse_state(s)?),
        (None, None) => StartState::AdaptedToGoal,
    };
    if args.threads == Some(0) {
        return Err(usage("--threads 0: expected at least 1".into()));
    }
    let cal = match &args.calibration {
        Some(p) => Calibration::load(p).map_err(|e| usage(e.to_string()))?,
        None => Calibration::default(),
    };
    let sensor = sensor_params(&cal)?;
    let s = &cal.sensor;

    // The bracket: every file read and checked before anything is computed.
    let mut shots = Vec::with_capacity(args.raws.len());
    for spec in &args.raws {
        let (file, exposure) = raw::parse_raw_spec(spec)?;
        let still = raw::read_raw(Path::new(file))?;
        shots.push((file.to_string(), exposure, still));
    }
    let (w, h) = (shots[0].2.width, shots[0].2.height);
    for (file, exposure, still) in &shots {
        if (still.width, still.height) != (w, h) {
            return Err(usage(format!(
                "--raw {file}: {}x{}, but {} is {w}x{h}; every exposure of a bracket must have \
                 the same size",
                still.width, still.height, shots[0].0
            )));
        }
        if let Some((other, _, _)) = shots
            .iter()
            .find(|(f, e, _)| f != file && (e - exposure).abs() <= 1e-9 * e.max(*exposure))
        {
            return Err(usage(format!(
                "--raw {file}@{exposure}: the same exposure time as {other}; a bracket needs \
                 distinct exposures"
            )));
        }
    }
    if shots.len() > mesopic_pipeline::radiance::MAX_EXPOSURES {
        return Err(usage(format!(
            "{} exposures; at most {} can be merged",
            shots.len(),
            mesopic_pipeline::radiance::MAX_EXPOSURES
        )));
    }
    let threads = args.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .min(8)
    });
    let settings = PipelineSettings {
        threads,
        exposures: shots.len(),
        start,
        render: RenderSettings {
            mode,
            tonemap,
            pupil: pupil(&cal),
            mesopic_compression: args.mesopic_compression,
            ..RenderSettings::default()
        },
        ..PipelineSettings::default()
    };
    let mut pipeline = Pipeline::new(w, h, s.cfa, sensor, display_params(&cal), settings)
        .map_err(|e| usage(format!("{}: {e}", shots[0].0)))?;
    for (i, (file, exposure, still)) in shots.iter().enumerate() {
        let bit_depth = s.bit_depth.min(16) as u8;
        let view = MosaicView::new(
            &still.data,
            w,
            h,
            w,
            bit_depth,
            s.black_level,
            s.white_level,
        )
        .map_err(|e| usage(format!("{file}: {e}")))?;
        view.check_samples()
            .map_err(|e| usage(format!("{file}: {e} (calibration white level)")))?;
        let meta = FrameMeta {
            sequence: i as u64,
            timestamp_ns: 0,
            exposure_s: *exposure,
            analogue_gain: 1.0,
        };
        pipeline
            .push_exposure(&view, &meta)
            .map_err(|e| usage(format!("{file}: {e}")))?;
    }
    let mut rgb = vec![0u8; 3 * w * h];
    let report = pipeline
        .render(&mut rgb)
        .map_err(|e| usage(format!("{}: {e}", shots[0].0)))?;
    image::RgbImage::from_raw(w as u32, h as u32, rgb)
        .expect("sizes match")
        .save_with_format(&args.out, image::ImageFormat::Png)
        .map_err(|e| CmdError::Runtime(format!("{}: cannot write: {e}", args.out.display())))?;
    if let Some(p) = &args.dump_lmsr {
        four::write_f32(p, pipeline.lmsr(), 1.0)?;
    }
    if let Some(p) = &args.dump_rgbp {
        let mut rgbp = Rgbp::new(w, h);
        pipeline
            .merged_rgbp(&mut rgbp)
            .map_err(|e| CmdError::Runtime(e.to_string()))?;
        four::write_f32(p, &rgbp, 1.0)?;
    }
    if args.json {
        let j = serde_json::json!({
            "l_cones": report.state.cones,
            "l_rods": report.state.rods,
            "goal_cones": report.goal.cones,
            "goal_rods": report.goal.rods,
            "saturated_pixels": report.saturated_pixels,
            "width": w,
            "height": h,
            "exposures": report.exposures,
            "mode": mode.name(),
            "tonemap": tonemap.name(),
            "kappa_mean": report.kappa_mean,
            "visible_pixels": report.visible_pixels,
        });
        println!("{j}");
    } else {
        eprintln!(
            "mesopic: {} exposure(s), {w}x{h}, viewer l = ({:.4e}, {:.4e}), goal ({:.4e}, \
             {:.4e}), {} saturated -> {}",
            report.exposures,
            report.state.cones,
            report.state.rods,
            report.goal.cones,
            report.goal.rods,
            report.saturated_pixels,
            args.out.display()
        );
    }
    Ok(())
}
