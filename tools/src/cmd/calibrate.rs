//! `mesopic calibrate spectral|response|scale` (cli.md): thin wrappers over the fits of
//! `mesopic-calibration`, each writing a calibration TOML (`calibration/README.md`).
//!
//! - `spectral`: A by Eq. 7 from a sensor CSV (R,G,B,P) against the eye (built-in, or an
//!   L,M,S,R CSV of normalised curves), optionally M by Eq. 9 from a display CSV (R,G,B
//!   emission); prints the Luther-Ives residual on the ColorChecker under D65, A, 4100 K, over
//!   all three and per illuminant (the D65 median is what `tests/tests/spectral_chart.rs`
//!   measures through the whole pipeline); `--json` prints the same figures as one JSON object
//!   on stdout: `{"median", "max", "worst", "illuminants": [{"name", "median", "max"}],
//!   "patches": [{"illuminant", "patch", "relative_error"}], "out"}` (fractions, not %).
//! - `response`: Debevec & Malik from a bracket of raw mosaics, one LUT per channel class.
//! - `scale`: the absolute scale from raw frames of a patch of known luminance.
//!
//! Raw stills are single-channel 16-bit PNG or TIFF, or PGM (P5), written `FILE@SECONDS`. The
//! raw files carry no gain, so frames are taken at unit gain.

use std::io::Write;
use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};
use mesopic_calibration::fit::reference_illuminants;
use mesopic_calibration::spectra::{eye_curves_model_units, photopic_y};
use mesopic_calibration::{
    absolute_scale, fit_display_matrix, fit_rgbp_to_lmsr, luther_ives_residual,
    recover_response_mosaic, Calibration, PartialCalibration, Response, ResponseParams, Spectra,
    SpectralTable,
};
use mesopic_pipeline::Channel;

use crate::error::CmdError;

/// Arguments of `mesopic calibrate`.
#[derive(Debug, Clone, Args)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    pub command: CalibrateCommand,
}

/// The calibration fits.
#[derive(Debug, Clone, Subcommand)]
pub enum CalibrateCommand {
    /// Fit A (RGBP -> LMSR, Eq. 7) from sensor curves, and M (Eq. 9) from display emission.
    Spectral(SpectralArgs),
    /// Recover the camera response (Debevec & Malik 1997) from a bracket of raw stills.
    Response(ResponseArgs),
    /// Set the absolute scale from raw stills of a patch of known luminance.
    Scale(ScaleArgs),
}

/// Arguments of `mesopic calibrate spectral`.
#[derive(Debug, Clone, Args)]
pub struct SpectralArgs {
    /// Sensor curves: CSV with columns wavelength_nm,R,G,B,P.
    #[arg(long, value_name = "SENSOR.csv")]
    pub sensor: PathBuf,
    /// Eye curves: CSV wavelength_nm,L,M,S,R, normalised (cone fundamentals and V' with peak
    /// 1); default the built-in Stockman & Sharpe 2-degree and CIE 1951 V'.
    #[arg(long, value_name = "EYE.csv")]
    pub eye: Option<PathBuf>,
    /// Display emission at full drive: CSV wavelength_nm,R,G,B, W sr^-1 m^-2 nm^-1.
    #[arg(long, value_name = "DISPLAY.csv")]
    pub display: Option<PathBuf>,
    /// Calibration whose other keys are kept (default: the shipped one).
    #[arg(long, value_name = "C.toml")]
    pub calibration: Option<PathBuf>,
    /// Output calibration TOML.
    #[arg(long, value_name = "C.toml")]
    pub out: PathBuf,
    /// Also print the Luther-Ives residual as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `mesopic calibrate response`.
#[derive(Debug, Clone, Args)]
pub struct ResponseArgs {
    /// A raw still and its exposure time in seconds; at least two.
    #[arg(long = "raw", value_name = "FILE@S", required = true)]
    pub raws: Vec<String>,
    /// Output: the calibration with the recovered response.
    #[arg(long, value_name = "RESPONSE.toml")]
    pub out: PathBuf,
    /// Smoothness weight lambda.
    #[arg(long, default_value_t = 10.0)]
    pub lambda: f64,
    /// Pixels sampled per channel.
    #[arg(long, value_name = "N", default_value_t = 1000)]
    pub samples: usize,
    /// Nodes at which the response is solved.
    #[arg(long, value_name = "K", default_value_t = 64)]
    pub nodes: usize,
    /// Calibration giving the CFA, bit depth, black and white levels (default: shipped).
    #[arg(long, value_name = "C.toml")]
    pub calibration: Option<PathBuf>,
}

/// Arguments of `mesopic calibrate scale`.
#[derive(Debug, Clone, Args)]
pub struct ScaleArgs {
    /// The calibration to rescale.
    #[arg(long, value_name = "C.toml")]
    pub calibration: PathBuf,
    /// A raw still of the patch and its exposure time in seconds.
    #[arg(long = "raw", value_name = "FILE@S", required = true)]
    pub raws: Vec<String>,
    /// The patch: left, top, width, height in pixels.
    #[arg(long, value_name = "X,Y,W,H")]
    pub region: String,
    /// The patch's photometer reading, cd/m^2.
    #[arg(long, value_name = "CD")]
    pub luminance: f64,
    /// Output calibration TOML.
    #[arg(long, value_name = "C.toml")]
    pub out: PathBuf,
}

/// Runs `mesopic calibrate ...`; progress and results are one-line summaries on stderr.
pub fn run(args: &CalibrateArgs) -> Result<(), CmdError> {
    match &args.command {
        CalibrateCommand::Spectral(a) => spectral(a),
        CalibrateCommand::Response(a) => response(a),
        CalibrateCommand::Scale(a) => scale(a),
    }
}

fn usage(e: impl std::fmt::Display) -> CmdError {
    CmdError::Usage(e.to_string())
}

fn base_calibration(path: &Option<PathBuf>) -> Result<Calibration, CmdError> {
    match path {
        Some(p) => Calibration::load(p).map_err(usage),
        None => Ok(Calibration::default()),
    }
}

fn write_out(path: &Path, text: &str) -> Result<(), CmdError> {
    std::fs::write(path, text)
        .map_err(|e| CmdError::Runtime(format!("{}: cannot write: {e}", path.display())))
}

fn spectral(a: &SpectralArgs) -> Result<(), CmdError> {
    let origin = a.sensor.display().to_string();
    let sensor = SpectralTable::load(&a.sensor)
        .map_err(usage)?
        .columns(["R", "G", "B", "P"], &origin)
        .map_err(usage)?;
    let eye = match &a.eye {
        Some(p) => {
            let origin = p.display().to_string();
            let [l, m, s, r] = SpectralTable::load(p)
                .map_err(usage)?
                .columns(["L", "M", "S", "R"], &origin)
                .map_err(usage)?;
            eye_curves_model_units(&[l, m, s], &r)
        }
        None => Spectra::builtin().eye_curves_model_units(),
    };
    let mut cal = base_calibration(&a.calibration)?;
    cal.sensor.a = fit_rgbp_to_lmsr(&sensor, &eye).map_err(usage)?;
    cal.sensor.name = format!(
        "fitted by mesopic calibrate spectral from {}",
        a.sensor.display()
    );
    // The fitted A is in the CSV's units; the absolute scale is set by `calibrate scale`.
    cal.sensor.scale = 1.0;
    let report = luther_ives_residual(
        &cal.sensor.a,
        &sensor,
        &eye,
        &Spectra::builtin().colorchecker,
        &reference_illuminants(),
    )
    .map_err(usage)?;
    let by = report.by_illuminant();
    let each: Vec<String> = by
        .iter()
        .map(|r| {
            format!(
                "{} median {:.2}%, max {:.2}%",
                r.illuminant,
                100.0 * r.median,
                100.0 * r.max
            )
        })
        .collect();
    eprintln!(
        "A fitted from {}; Luther-Ives residual over 24 ColorChecker patches x (D65, A, 4100 K): \
         median {:.2}%, max {:.2}% ({}); per illuminant: {}",
        a.sensor.display(),
        100.0 * report.median,
        100.0 * report.max,
        report.worst,
        each.join("; ")
    );
    let json = a.json.then(|| {
        serde_json::json!({
            "median": report.median,
            "max": report.max,
            "worst": report.worst,
            "illuminants": by.iter().map(|r| serde_json::json!({
                "name": r.illuminant, "median": r.median, "max": r.max,
            })).collect::<Vec<_>>(),
            "patches": report.patches.iter().map(|p| serde_json::json!({
                "illuminant": p.illuminant, "patch": p.patch, "relative_error": p.relative_error,
            })).collect::<Vec<_>>(),
            "out": a.out.display().to_string(),
        })
    });
    let mut text = cal.sensor.to_toml_section();
    if let Some(p) = &a.display {
        let origin = p.display().to_string();
        let display = SpectralTable::load(p)
            .map_err(usage)?
            .columns(["R", "G", "B"], &origin)
            .map_err(usage)?;
        cal.display.m = fit_display_matrix(&display, &eye).map_err(usage)?;
        cal.display.name = format!("fitted by mesopic calibrate spectral from {}", p.display());
        text = format!("{text}\n{}", cal.display.to_toml_section());
        eprintln!("M fitted from {}", p.display());
    }
    write_out(&a.out, &text)?;
    if let Some(j) = json {
        // A closed stdout (`| head`) is the reader's choice, not an error of the fit.
        let _ = writeln!(std::io::stdout(), "{j}");
    }
    Ok(())
}

/// A raw mosaic of a bracket, as the fits take it.
#[derive(Debug)]
struct RawStill {
    width: usize,
    height: usize,
    pixels: Vec<u16>,
    exposure_s: f64,
    name: String,
}

fn read_raws(specs: &[String]) -> Result<Vec<RawStill>, CmdError> {
    Ok(crate::io::raw::read_bracket(specs)?
        .into_iter()
        .map(|f| RawStill {
            width: f.still.width,
            height: f.still.height,
            pixels: f.still.data,
            exposure_s: f.exposure_s,
            name: f.name,
        })
        .collect())
}

fn response(a: &ResponseArgs) -> Result<(), CmdError> {
    let mut cal = base_calibration(&a.calibration)?;
    let raws = read_raws(&a.raws)?;
    let s = &cal.sensor;
    let params = ResponseParams {
        bit_depth: s.bit_depth,
        black_level: s.black_level,
        white_level: s.white_level,
        nodes: a.nodes,
        lambda: a.lambda,
        samples: a.samples,
        lut_entries: 256.min(1usize << s.bit_depth),
    };
    let frames: Vec<&[u16]> = raws.iter().map(|r| r.pixels.as_slice()).collect();
    let times: Vec<f64> = raws.iter().map(|r| r.exposure_s).collect();
    let lut =
        recover_response_mosaic(&frames, raws[0].width, &s.cfa, &times, &params).map_err(usage)?;
    cal.sensor.response = Response::Lut(lut);
    eprintln!(
        "response recovered from {} exposures, {} nodes, lambda {}",
        raws.len(),
        a.nodes,
        a.lambda
    );
    write_out(&a.out, &cal.sensor.to_toml_section())
}

fn parse_region(text: &str) -> Result<[usize; 4], CmdError> {
    let parts: Vec<Option<usize>> = text.split(',').map(|p| p.trim().parse().ok()).collect();
    match parts.as_slice() {
        [Some(x), Some(y), Some(w), Some(h)] if *w > 0 && *h > 0 => Ok([*x, *y, *w, *h]),
        _ => Err(usage(format!(
            "--region {text:?}: expected X,Y,W,H (pixels, W and H positive)"
        ))),
    }
}

fn scale(a: &ScaleArgs) -> Result<(), CmdError> {
    let partial = PartialCalibration::load(&a.calibration).map_err(usage)?;
    let mut cal = partial.clone().complete();
    let [x0, y0, w, h] = parse_region(&a.region)?;
    let raws = read_raws(&a.raws)?;
    let s = &cal.sensor;
    if x0 + w > raws[0].width || y0 + h > raws[0].height {
        return Err(usage(format!(
            "--region {}: outside the {}x{} image",
            a.region, raws[0].width, raws[0].height
        )));
    }
    // Mean linear value per channel per second, over the frames where the region is unsaturated.
    let mut sum = [0.0f64; 4];
    let mut frames_used = 0usize;
    for r in &raws {
        let mut acc = [0.0f64; 4];
        let mut n = [0usize; 4];
        let mut saturated = false;
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                let z = r.pixels[y * r.width + x];
                saturated |= z >= s.white_level;
                let c = s.cfa.channel_at(x, y);
                let lin = match &s.response {
                    Response::Linear => f64::from(z.saturating_sub(s.black_level)),
                    Response::Lut(l) => l.eval(c.index(), f64::from(z)),
                };
                acc[c.index()] += lin;
                n[c.index()] += 1;
            }
        }
        if saturated || n.contains(&0) {
            eprintln!("{}: region saturated or missing a channel, skipped", r.name);
            continue;
        }
        for c in Channel::ALL {
            sum[c.index()] += acc[c.index()] / n[c.index()] as f64 / r.exposure_s;
        }
        frames_used += 1;
    }
    if frames_used == 0 {
        return Err(usage(
            "no --raw frame has the region unsaturated with every channel in it",
        ));
    }
    let b = sum.map(|v| v / frames_used as f64);
    let lmsr: [f64; 4] =
        std::array::from_fn(|e| s.scale * (0..4).map(|k| s.a[e][k] * b[k]).sum::<f64>());
    let factor = absolute_scale(photopic_y(&lmsr), a.luminance).map_err(usage)?;
    eprintln!(
        "region reads {:.6} cd/m^2 with the current scale; scale x {factor:.6}",
        photopic_y(&lmsr)
    );
    cal.sensor.scale *= factor;
    // Keep the file's sections: write the sensor, plus display/viewer if the input had them.
    let mut text = cal.sensor.to_toml_section();
    if partial.display.is_some() {
        text = format!("{text}\n{}", cal.display.to_toml_section());
    }
    if partial.viewer.is_some() {
        text = format!("{text}\n{}", cal.viewer.to_toml_section());
    }
    write_out(&a.out, &text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_specs_and_regions_are_checked() {
        let specs = |s: &str| vec![s.to_string()];
        assert!(read_raws(&specs("shot.png"))
            .unwrap_err()
            .to_string()
            .contains("FILE@SECONDS"));
        assert!(read_raws(&specs("shot.png@-1"))
            .unwrap_err()
            .to_string()
            .contains("positive"));
        assert_eq!(parse_region("1, 2,30,40").unwrap(), [1, 2, 30, 40]);
        assert!(parse_region("1,2,0,4").is_err());
        assert!(parse_region("1,2,3").is_err());
    }
}
