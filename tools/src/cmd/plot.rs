//! `mesopic plot adaptation` (paper Figure 5b, optionally beside Figure 5a's data) and
//! `mesopic plot scaling` (paper Figure 6): PNG charts with axes, units and a legend, drawn
//! with plotters into an RGB buffer and encoded with the `image` crate. Text uses an embedded
//! subset of DejaVu Sans (`tools/assets/`, license beside it), so no system font is needed.
//!
//! # Putting Hecht, Haig & Chase 1937 on the model's axes
//! Both panels of `plot adaptation --hecht` share their axes: x is minutes in the dark, y is
//! log10 of the threshold in cd/m^2 (rods: scotopic cd/m^2).
//! - Hecht's thresholds are "log I" in micro-micro-lamberts: 1 uuL = 1e-12 lambert and
//!   1 lambert = 1e4/pi cd/m^2, so log10(cd/m^2) = log I - 8.497.
//! - Hecht's pre-adaptation intensities are retinal illuminances (263 to 400,000 trolands,
//!   "photons" in the old name). The model needs the field's luminance: it is the `L` with
//!   `L * A(L) = trolands`, `A` the Pokorny & Smith pupil area (the model's default pupil),
//!   solved by bisection; the field is taken as D65-like (R = 2.465 Y).
//! - The model is then fully adapted to that field and put in darkness at t = 0 (both goals
//!   at their lower clamps, 1e-4 and 1e-6).
//!
//! The two y quantities are not the same measurement: Hecht's is the absolute threshold of a
//! violet test flash, the model's the lower edge of the visible window. As in the paper's
//! Figure 5, what should agree is the shape: the cone branch settling in minutes, the rod
//! branch taking over and settling in about 40 minutes, dimmer pre-adaptation adapting faster.
//!
//! Two known slips of the printed table are corrected on reading (model.md section 10): the
//! last S.H./263 row is labelled C.H. (it continues the S.H. series), and C.H./19500 at
//! 9.0 min reads 5.45 where the series needs 4.45 (the shipped copy already has 4.45; the
//! correction applies to a copy that does not).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use clap::{Args, Subcommand};
use mesopic_pipeline::model::{
    AdaptationParams, AdaptationState, Class, PupilModel, Scaling, ScalingParams, Thresholds,
};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::CmdError;

/// The Hecht, Haig & Chase 1937 table (copied from shared/data; see the module docs).
const HECHT_CSV: &str = include_str!("../../../calibration/data/hecht_haig_chase_1937.csv");

/// DejaVu Sans, ASCII plus a few symbols (see tools/assets/LICENSE-DejaVu.txt).
const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans-subset.ttf");

/// log10(cd/m^2) - log10(uuL): 1 uuL = 1e-12 L = 1e-12 * 1e4 / pi cd/m^2.
const LOG10_UUL_TO_CD_M2: f64 = -8.497_149_872_694_134;

/// Hecht's five pre-adaptation intensities, trolands.
const HECHT_TROLANDS: [f64; 5] = [263.0, 3800.0, 19500.0, 38900.0, 400_000.0];

/// Minutes of darkness shown (Hecht measured up to about 40).
const DARK_MINUTES: f64 = 40.0;

/// One colour per pre-adaptation intensity (dim to bright), distinguishable in print.
const PALETTE: [RGBColor; 5] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x94, 0x67, 0xbd),
];

/// The `plot` subcommands.
#[derive(Debug, Clone, Subcommand)]
pub enum PlotCommand {
    /// Threshold vs time in the dark for several pre-adaptation intensities (Figure 5b).
    Adaptation(PlotAdaptationArgs),
    /// The scaling function s-, s+ and their product (Figure 6).
    Scaling(PlotScalingArgs),
}

/// Arguments of `mesopic plot adaptation`.
#[derive(Debug, Clone, Args)]
pub struct PlotAdaptationArgs {
    /// The PNG to write.
    #[arg(long, value_name = "FIG.png")]
    pub out: PathBuf,
    /// Also write the plotted numbers as CSV.
    #[arg(long, value_name = "FIG.csv")]
    pub csv: Option<PathBuf>,
    /// Draw the Hecht, Haig & Chase 1937 measurements beside the model (Figure 5a).
    #[arg(long)]
    pub hecht: bool,
}

/// Arguments of `mesopic plot scaling` (defaults: the Figure 6 caption).
#[derive(Debug, Clone, Args)]
pub struct PlotScalingArgs {
    /// The PNG to write.
    #[arg(long, value_name = "FIG.png")]
    pub out: PathBuf,
    /// Also write the plotted numbers as CSV.
    #[arg(long, value_name = "FIG.csv")]
    pub csv: Option<PathBuf>,
    /// Threshold l (cd/m^2).
    #[arg(long, default_value_t = 30.0, allow_negative_numbers = true)]
    pub l: f64,
    /// Visible range rho.
    #[arg(long, default_value_t = 2.3, allow_negative_numbers = true)]
    pub rho: f64,
    /// Minimum-threshold smoothing alpha0.
    #[arg(long, default_value_t = 100.0, allow_negative_numbers = true)]
    pub alpha0: f64,
    /// Maximum-threshold smoothing alpha1.
    #[arg(long, default_value_t = 1.1, allow_negative_numbers = true)]
    pub alpha1: f64,
}

/// Runs a `plot` subcommand.
pub fn run(cmd: &PlotCommand) -> Result<(), CmdError> {
    match cmd {
        PlotCommand::Adaptation(a) => plot_adaptation(a),
        PlotCommand::Scaling(a) => plot_scaling(a),
    }
}

fn check_png(out: &Path) -> Result<(), CmdError> {
    let ok = out
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if ok {
        Ok(())
    } else {
        Err(CmdError::Usage(format!(
            "--out {}: expected a .png file name",
            out.display()
        )))
    }
}

fn register_font() -> Result<(), CmdError> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(CmdError::Runtime(
            "the embedded chart font could not be loaded".into(),
        ))
    }
}

fn draw_err(out: &Path) -> impl Fn(String) -> CmdError + '_ {
    move |e| CmdError::Runtime(format!("drawing {}: {e}", out.display()))
}

/// Draws with `f` on a `w x h` white canvas and saves it as PNG.
fn render(
    out: &Path,
    (w, h): (u32, u32),
    f: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), String>,
) -> Result<(), CmdError> {
    register_font()?;
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| draw_err(out)(e.to_string()))?;
        f(&root).map_err(draw_err(out))?;
        root.present().map_err(|e| draw_err(out)(e.to_string()))?;
    }
    let img = image::RgbImage::from_raw(w, h, buf)
        .ok_or_else(|| CmdError::Runtime("chart buffer has the wrong size".into()))?;
    img.save_with_format(out, image::ImageFormat::Png)
        .map_err(|e| CmdError::Runtime(format!("writing {}: {e}", out.display())))
}

fn write_csv(path: &Path, text: &str) -> Result<(), CmdError> {
    std::fs::write(path, text)
        .map_err(|e| CmdError::Runtime(format!("writing {}: {e}", path.display())))
}

fn s<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

// ---------------------------------------------------------------------------------------
// Figure 5

/// One measurement of Hecht, Haig & Chase 1937.
#[derive(Debug, Clone, PartialEq)]
pub struct HechtPoint {
    pub observer: String,
    pub adapting_td: f64,
    pub t_min: f64,
    /// log10 threshold, micro-micro-lamberts.
    pub log_uul: f64,
}

/// Parses the table (header `Observer,adaptation_I,Time,Log_I`; intensities like
/// "400k photons") and applies the two corrections of the module docs.
pub fn parse_hecht(text: &str) -> Result<Vec<HechtPoint>, CmdError> {
    let mut out: Vec<HechtPoint> = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |what: &str| CmdError::Runtime(format!("Hecht table line {}: {what}", i + 1));
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != 4 {
            return Err(bad("expected 4 fields"));
        }
        let intensity = f[1].trim_end_matches("photons").trim();
        let adapting_td = match intensity.strip_suffix('k') {
            Some(k) => k.parse::<f64>().map(|v| v * 1e3),
            None => intensity.parse::<f64>(),
        }
        .map_err(|_| bad("bad intensity"))?;
        let t_min: f64 = f[2].parse().map_err(|_| bad("bad time"))?;
        let mut log_uul: f64 = f[3].parse().map_err(|_| bad("bad threshold"))?;
        let mut observer = f[0].to_string();
        // Slip 1: a C.H. row that continues an S.H. series (same intensity, later time).
        if let Some(prev) = out.last() {
            if observer == "C.H."
                && prev.observer == "S.H."
                && prev.adapting_td == adapting_td
                && t_min > prev.t_min
            {
                observer = "S.H.".into();
            }
        }
        // Slip 2: C.H./19500 at 9.0 min printed 5.45 for 4.45.
        if observer == "C.H." && adapting_td == 19500.0 && t_min == 9.0 && log_uul == 5.45 {
            log_uul = 4.45;
        }
        out.push(HechtPoint {
            observer,
            adapting_td,
            t_min,
            log_uul,
        });
    }
    Ok(out)
}

/// The luminance (cd/m^2) whose retinal illuminance through the Pokorny & Smith pupil is
/// `td` trolands: `L * A(L) = td` (monotonic in L), by bisection on log10 L.
pub fn luminance_for_trolands(td: f64) -> f64 {
    let (mut lo, mut hi) = (-10.0f64, 12.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        let l = 10f64.powf(mid);
        if l * PupilModel::PokornySmith.area_mm2(l) < td {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    10f64.powf(0.5 * (lo + hi))
}

/// Model curves for one pre-adaptation luminance: (minutes, log10 l_cones, log10 l_rods),
/// every 12 s of a 1 s step simulation.
pub fn dark_adaptation_curve(params: &AdaptationParams, y: f64) -> Vec<(f64, f64, f64)> {
    let mut state = match AdaptationState::adapted_to(params, y, None) {
        Ok(s) => s,
        Err(_) => return Vec::new(),
    };
    let dark = Thresholds {
        cones: params.clamps(Class::Cones).0,
        rods: params.clamps(Class::Rods).0,
    };
    let seconds = (DARK_MINUTES * 60.0) as usize;
    let mut out = vec![(0.0, state.l_cones.log10(), state.l_rods.log10())];
    for i in 1..=seconds {
        state.advance(params, dark, 1.0);
        if i % 12 == 0 {
            out.push((i as f64 / 60.0, state.l_cones.log10(), state.l_rods.log10()));
        }
    }
    out
}

fn fmt_td(td: f64) -> String {
    if td >= 1e5 {
        format!("{}k td", td / 1e3)
    } else {
        format!("{td} td")
    }
}

fn plot_adaptation(args: &PlotAdaptationArgs) -> Result<(), CmdError> {
    check_png(&args.out)?;
    let params = AdaptationParams::default();
    let fields: Vec<(f64, f64)> = HECHT_TROLANDS
        .iter()
        .map(|&td| (td, luminance_for_trolands(td)))
        .collect();
    let curves: Vec<Vec<(f64, f64, f64)>> = fields
        .iter()
        .map(|&(_, y)| dark_adaptation_curve(&params, y))
        .collect();
    let hecht = if args.hecht {
        Some(parse_hecht(HECHT_CSV)?)
    } else {
        None
    };

    if let Some(path) = &args.csv {
        let mut text = String::from("source,adapting_td,adapting_cd_m2,t_min,log10_threshold\n");
        for (&(td, y), c) in fields.iter().zip(&curves) {
            for &(t, lc, _) in c {
                text += &format!("model cones,{td},{y:.6e},{t:.4},{lc:.6}\n");
            }
            for &(t, _, lr) in c {
                text += &format!("model rods,{td},{y:.6e},{t:.4},{lr:.6}\n");
            }
        }
        if let Some(h) = &hecht {
            for p in h {
                let y = luminance_for_trolands(p.adapting_td);
                let v = p.log_uul + LOG10_UUL_TO_CD_M2;
                text += &format!(
                    "Hecht {},{},{y:.6e},{},{v:.6}\n",
                    p.observer, p.adapting_td, p.t_min
                );
            }
        }
        write_csv(path, &text)?;
    }

    let size = if hecht.is_some() {
        (1700, 760)
    } else {
        (950, 760)
    };
    render(&args.out, size, |root| {
        let (left, right) = if hecht.is_some() {
            let (a, b) = root.split_horizontally(size.0 / 2 + 40);
            (a, Some(b))
        } else {
            (root.clone(), None)
        };
        let y_range = -6.5f64..4.0f64;
        let x_desc = "time in the dark (min)";
        let y_desc = "log10 threshold (cd/m², rods: scotopic cd/m²)";
        // Model panel.
        let mut chart = ChartBuilder::on(&left)
            .caption("Model: dark adaptation (paper Fig. 5b)", ("sans-serif", 26))
            .margin(16)
            .x_label_area_size(50)
            .y_label_area_size(70)
            .build_cartesian_2d(0f64..DARK_MINUTES, y_range.clone())
            .map_err(s)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(s)?;
        for (k, (c, &(td, y))) in curves.iter().zip(&fields).enumerate() {
            let color = PALETTE[k];
            chart
                .draw_series(LineSeries::new(
                    c.iter().map(|p| (p.0, p.1)),
                    color.stroke_width(2),
                ))
                .map_err(s)?
                .label(format!("{} ({y:.0} cd/m²)", fmt_td(td)))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
                });
            chart
                .draw_series(DashedLineSeries::new(
                    c.iter().map(|p| (p.0, p.2)),
                    8,
                    5,
                    color.stroke_width(2),
                ))
                .map_err(s)?;
        }
        chart
            .draw_series(LineSeries::new(
                std::iter::empty::<(f64, f64)>(),
                BLACK.stroke_width(2),
            ))
            .map_err(s)?
            .label("cones (solid)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], BLACK.stroke_width(2)));
        chart
            .draw_series(LineSeries::new(
                std::iter::empty::<(f64, f64)>(),
                BLACK.stroke_width(2),
            ))
            .map_err(s)?
            .label("rods (dashed)")
            .legend(|(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new(vec![(0, 0), (8, 0)], BLACK.stroke_width(2))
                    + PathElement::new(vec![(14, 0), (22, 0)], BLACK.stroke_width(2))
            });
        let note = ("sans-serif", 15).into_font().color(&RGBColor(70, 70, 70));
        for (i, line) in [
            "Rod curves coincide: every pre-adaptation puts the rods at",
            "their ceiling (l_rods <= 1e2/rho). Darkness from t = 0.",
        ]
        .iter()
        .enumerate()
        {
            let at = (15.0, -2.6 - 0.32 * i as f64);
            chart
                .draw_series(std::iter::once(Text::new(*line, at, note.clone())))
                .map_err(s)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .map_err(s)?;

        // Hecht panel.
        if let (Some(area), Some(h)) = (right, &hecht) {
            let mut chart = ChartBuilder::on(&area)
                .caption(
                    "Hecht, Haig & Chase 1937 (paper Fig. 5a)",
                    ("sans-serif", 26),
                )
                .margin(16)
                .x_label_area_size(50)
                .y_label_area_size(70)
                .build_cartesian_2d(0f64..DARK_MINUTES, y_range)
                .map_err(s)?;
            chart
                .configure_mesh()
                .x_desc(x_desc)
                .y_desc("log10 threshold (cd/m²) = log µµL − 8.497")
                .x_label_formatter(&|x| format!("{x:.0}"))
                .y_label_formatter(&|y| format!("{y:.0}"))
                .label_style(("sans-serif", 16))
                .axis_desc_style(("sans-serif", 18))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(s)?;
            for (k, &td) in HECHT_TROLANDS.iter().enumerate() {
                let color = PALETTE[k];
                for obs in ["S.H.", "C.H.", "A.M.C."] {
                    let pts: Vec<(f64, f64)> = h
                        .iter()
                        .filter(|p| p.adapting_td == td && p.observer == obs)
                        .map(|p| (p.t_min, p.log_uul + LOG10_UUL_TO_CD_M2))
                        .collect();
                    let width = if obs == "S.H." { 2 } else { 1 };
                    chart
                        .draw_series(LineSeries::new(
                            pts.iter().copied(),
                            color.stroke_width(width),
                        ))
                        .map_err(s)?;
                    match obs {
                        "S.H." => chart
                            .draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled())))
                            .map_err(s)?,
                        "C.H." => chart
                            .draw_series(
                                pts.iter()
                                    .map(|&p| TriangleMarker::new(p, 5, color.filled())),
                            )
                            .map_err(s)?,
                        _ => chart
                            .draw_series(
                                pts.iter().map(|&p| Cross::new(p, 4, color.stroke_width(2))),
                            )
                            .map_err(s)?,
                    };
                }
                chart
                    .draw_series(LineSeries::new(std::iter::empty::<(f64, f64)>(), color))
                    .map_err(s)?
                    .label(fmt_td(td))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3))
                    });
            }
            let grey = RGBColor(60, 60, 60);
            chart
                .draw_series(LineSeries::new(std::iter::empty::<(f64, f64)>(), grey))
                .map_err(s)?
                .label("S.H.")
                .legend(move |(x, y)| Circle::new((x + 12, y), 4, grey.filled()));
            chart
                .draw_series(LineSeries::new(std::iter::empty::<(f64, f64)>(), grey))
                .map_err(s)?
                .label("C.H.")
                .legend(move |(x, y)| TriangleMarker::new((x + 12, y), 5, grey.filled()));
            chart
                .draw_series(LineSeries::new(std::iter::empty::<(f64, f64)>(), grey))
                .map_err(s)?
                .label("A.M.C.")
                .legend(move |(x, y)| Cross::new((x + 12, y), 4, grey.stroke_width(2)));
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .label_font(("sans-serif", 15))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(180, 180, 180))
                .draw()
                .map_err(s)?;
        }
        Ok(())
    })
}

// ---------------------------------------------------------------------------------------
// Figure 6

/// Samples of (x, s-, s+, s), log-spaced on [t0 / 3, 2.5 t2], with the three breakpoints
/// included exactly.
pub fn scaling_samples(sc: &Scaling) -> Vec<(f64, f64, f64, f64)> {
    let (t0, t1, t2) = sc.breakpoints();
    let (lo, hi) = ((t0 / 3.0).log10(), (2.5 * t2).log10());
    let n = 800;
    let mut xs: Vec<f64> = (0..=n)
        .map(|i| 10f64.powf(lo + (hi - lo) * i as f64 / n as f64))
        .collect();
    xs.extend([t0, t1, t2]);
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    xs.into_iter()
        .map(|x| (x, sc.minus(x), sc.plus(x), sc.both(x)))
        .collect()
}

fn plot_scaling(args: &PlotScalingArgs) -> Result<(), CmdError> {
    check_png(&args.out)?;
    let params = ScalingParams {
        rho: args.rho,
        alpha0: args.alpha0,
        alpha1: args.alpha1,
    };
    let sc = Scaling::new(&params, args.l).map_err(|e| CmdError::Usage(format!("scaling: {e}")))?;
    let samples = scaling_samples(&sc);
    if let Some(path) = &args.csv {
        let mut text = String::from("x,s_minus,s_plus,s\n");
        for &(x, a, b, c) in &samples {
            text += &format!("{x:.6e},{a:.8},{b:.8},{c:.8}\n");
        }
        write_csv(path, &text)?;
    }
    let (t0, t1, t2) = sc.breakpoints();
    let x_min = samples.first().map_or(0.1, |p| p.0);
    let x_max = samples.last().map_or(1.0, |p| p.0);
    let y_max = samples.iter().map(|p| p.2.max(p.3)).fold(1.0, f64::max) * 1.12;
    render(&args.out, (1000, 700), |root| {
        let caption = format!(
            "Scaling function (paper Fig. 6): l = {}, ρ = {}, α0 = {}, α1 = {}",
            args.l, args.rho, args.alpha0, args.alpha1
        );
        let mut chart = ChartBuilder::on(root)
            .caption(caption, ("sans-serif", 24))
            .margin(18)
            .x_label_area_size(50)
            .y_label_area_size(60)
            .build_cartesian_2d((x_min..x_max).log_scale(), 0f64..y_max)
            .map_err(s)?;
        chart
            .configure_mesh()
            .x_desc("luminance x (cd/m², log scale)")
            .x_label_formatter(&|x| format!("{x}"))
            .y_label_formatter(&|y| format!("{y:.1}"))
            .y_desc("scale factor")
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(s)?;
        let grey = RGBColor(150, 150, 150);
        for (t, name) in [(t0, "t0 = l/α0"), (t1, "t1 = l"), (t2, "t2 = l·ρ")] {
            chart
                .draw_series(DashedLineSeries::new(
                    vec![(t, 0.0), (t, y_max)],
                    4,
                    4,
                    grey.stroke_width(1),
                ))
                .map_err(s)?;
            chart
                .draw_series(std::iter::once(Text::new(
                    name,
                    (t * 1.04, y_max * 0.96),
                    ("sans-serif", 15).into_font().color(&RGBColor(90, 90, 90)),
                )))
                .map_err(s)?;
        }
        let blue = RGBColor(0x1f, 0x77, 0xb4);
        let red = RGBColor(0xd6, 0x27, 0x28);
        chart
            .draw_series(LineSeries::new(
                samples.iter().map(|p| (p.0, p.3)),
                BLACK.stroke_width(3),
            ))
            .map_err(s)?
            .label("s(x) = s+(x) · s-(x)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], BLACK.stroke_width(3)));
        chart
            .draw_series(DashedLineSeries::new(
                samples.iter().map(|p| (p.0, p.1)),
                10,
                6,
                blue.stroke_width(2),
            ))
            .map_err(s)?
            .label("s-(x): Planck taper, 0 at t0, 1 at t1")
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], blue.stroke_width(2))
            });
        chart
            .draw_series(DashedLineSeries::new(
                samples.iter().map(|p| (p.0, p.2)),
                10,
                6,
                red.stroke_width(2),
            ))
            .map_err(s)?
            .label("s+(x): 1 below t2, C1, superlinear above")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], red.stroke_width(2)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font(("sans-serif", 16))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .map_err(s)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hecht_table_parses_with_corrections() {
        let h = parse_hecht(HECHT_CSV).unwrap();
        assert_eq!(h.len(), 359);
        // Slip 1: the row after S.H./263 at 27.5 min is S.H.'s (29.6 min, 2.53).
        let row = h
            .iter()
            .find(|p| p.adapting_td == 263.0 && p.t_min == 29.6)
            .unwrap();
        assert_eq!(row.observer, "S.H.");
        assert_eq!(
            h.iter()
                .filter(|p| p.observer == "S.H." && p.adapting_td == 263.0)
                .count(),
            21
        );
        // Slip 2 applies to the printed value.
        let fixed = parse_hecht("h\nC.H.,19500 photons,9.0,5.45\n").unwrap();
        assert_eq!(fixed[0].log_uul, 4.45);
        assert_eq!(
            h[0],
            HechtPoint {
                observer: "S.H.".into(),
                adapting_td: 4e5,
                t_min: 0.19,
                log_uul: 8.26
            }
        );
        assert!(parse_hecht("h\nS.H.,x photons,1,2\n").is_err());
    }

    #[test]
    fn trolands_invert_through_the_pupil() {
        // 1 cd/m^2 -> 5 mm pupil, 19.635 mm^2, 19.635 td.
        assert!((luminance_for_trolands(19.634954) - 1.0).abs() < 1e-6);
        for td in HECHT_TROLANDS {
            let l = luminance_for_trolands(td);
            assert!((l * PupilModel::PokornySmith.area_mm2(l) / td - 1.0).abs() < 1e-9);
        }
    }

    #[test]
    fn dark_curves_fall_cones_first_and_dimmer_is_faster() {
        let p = AdaptationParams::default();
        let bright = dark_adaptation_curve(&p, luminance_for_trolands(4e5));
        let dim = dark_adaptation_curve(&p, luminance_for_trolands(263.0));
        assert_eq!(bright.len(), 201);
        // After 10 minutes the cones have settled at their floor (log10 1e-4 = -4) within
        // 0.1, the rods not yet; by 40 minutes the rods are within 0.2 of 1e-6.
        let at =
            |c: &[(f64, f64, f64)], m: f64| *c.iter().find(|q| (q.0 - m).abs() < 1e-9).unwrap();
        assert!((at(&bright, 10.0).1 + 4.0).abs() < 0.1);
        assert!(at(&bright, 10.0).2 > -5.0);
        assert!((at(&bright, 40.0).2 + 6.0).abs() < 0.2);
        // Dimmer pre-adaptation starts lower and its cones reach -3.9 sooner.
        let first_below = |c: &[(f64, f64, f64)]| c.iter().find(|q| q.1 < -3.9).map(|q| q.0);
        assert!(dim[0].1 < bright[0].1);
        assert!(first_below(&dim).unwrap() < first_below(&bright).unwrap());
        // Every Hecht pre-adaptation (>= 28 cd/m^2, R >= 70) is above the rods' ceiling
        // (1e2 / rho = 0.0625 scotopic cd/m^2 is the goal of R = 2.5): the rod curves coincide.
        assert_eq!(dim[0].2, bright[0].2);
        assert_eq!(at(&dim, 20.0).2, at(&bright, 20.0).2);
    }

    #[test]
    fn scaling_samples_include_breakpoints() {
        let sc = Scaling::new(
            &ScalingParams {
                rho: 2.3,
                alpha0: 100.0,
                alpha1: 1.1,
            },
            30.0,
        )
        .unwrap();
        let v = scaling_samples(&sc);
        assert!(v.iter().any(|p| p.0 == 0.3 && p.1 == 0.0));
        assert!(v[0].0 > 0.0 && v.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(v.iter().any(|p| p.0 == 30.0 && p.1 == 1.0));
        assert!(v.iter().any(|p| (p.0 - 69.0).abs() < 1e-9 && p.2 == 1.0));
        assert!(v.last().unwrap().3 > 1.0);
    }
}
