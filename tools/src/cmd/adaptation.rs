//! `mesopic adaptation`: the time course of adaptation after a uniform field steps at t = 0
//! from `--from` to `--to` (photopic cd/m^2, optional `:R` scotopic cd/m^2, else the D65
//! ratio 2.465), the viewer fully adapted to `--from` (cli.md).
//!
//! With `--csv FILE|-` it writes one row per step from t = 0 with the columns
//! `t_s,goal_cones,goal_rods,l_cones,l_rods` (cd/m^2 and scotopic cd/m^2); without it, a
//! two-line summary (start, goal, and when each class is within 0.1 log10 of its goal).
//! Bad input is one line on stderr and exit code 2 (see [`CmdError`]).

use std::io::Write;

use crate::error::CmdError;
use clap::Args;
use mesopic_pipeline::model::{AdaptationParams, AdaptationState, Thresholds};

/// Longest table the command writes: 10 million rows (about 600 MB of CSV); more is a typo.
const MAX_ROWS: f64 = 1e7;

/// Distance from the goal, log10 units, at which the summary calls a class adapted.
const SETTLED_LOG10: f64 = 0.1;

/// Arguments of `mesopic adaptation`.
#[derive(Debug, Clone, Args)]
pub struct AdaptationArgs {
    /// The field before t = 0, to which the viewer is fully adapted: Y cd/m^2, optionally
    /// ":R" scotopic cd/m^2 (default R = 2.465 Y, D65).
    #[arg(long, value_name = "Y[:R]", allow_hyphen_values = true)]
    pub from: String,
    /// The field from t = 0 on: Y cd/m^2, optionally ":R" scotopic cd/m^2.
    #[arg(long, value_name = "Y[:R]", allow_hyphen_values = true)]
    pub to: String,
    /// Duration to simulate, minutes.
    #[arg(
        long,
        value_name = "M",
        default_value = "40",
        allow_hyphen_values = true
    )]
    pub minutes: String,
    /// Time step (one row per step), seconds.
    #[arg(
        long,
        value_name = "S",
        default_value = "1",
        allow_hyphen_values = true
    )]
    pub step: String,
    /// Write the table to FILE, or to stdout with "-".
    #[arg(long, value_name = "FILE|-")]
    pub csv: Option<String>,
}

/// One uniform field: photopic and scotopic luminance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Field {
    pub y: f64,
    pub r: Option<f64>,
}

/// Parses `Y[:R]` (both > 0 and finite). `what` names the option in the message.
pub fn parse_field(what: &str, text: &str) -> Result<Field, CmdError> {
    let bad = |detail: &str| {
        CmdError::Usage(format!(
            "{what} {text:?}: {detail}; expected Y[:R] in cd/m^2, e.g. 1e4 or 0.01:0.03"
        ))
    };
    let mut parts = text.split(':');
    let y_text = parts.next().unwrap_or("");
    let r_text = parts.next();
    if parts.next().is_some() {
        return Err(bad("more than one ':'"));
    }
    let num = |s: &str, name: &str| -> Result<f64, CmdError> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| bad(&format!("{name} is not a number")))?;
        if !v.is_finite() || v <= 0.0 {
            return Err(bad(&format!("{name} must be a finite luminance > 0")));
        }
        Ok(v)
    };
    let y = num(y_text, "Y")?;
    let r = r_text.map(|s| num(s, "R")).transpose()?;
    Ok(Field { y, r })
}

/// One row of the table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    pub t_s: f64,
    pub goal: Thresholds,
    pub state: Thresholds,
}

/// Parses a number option (one clear line when it is not a number).
fn parse_number(option: &str, text: &str) -> Result<f64, CmdError> {
    text.trim()
        .parse()
        .map_err(|_| CmdError::Usage(format!("{option} {text:?}: not a number")))
}

/// Checks `minutes` and `step` and returns the number of steps.
pub fn check_duration(minutes: f64, step: f64) -> Result<usize, CmdError> {
    if !minutes.is_finite() || minutes <= 0.0 {
        return Err(CmdError::Usage(format!(
            "--minutes {minutes}: expected a duration > 0"
        )));
    }
    if !step.is_finite() || step <= 0.0 {
        return Err(CmdError::Usage(format!(
            "--step {step}: expected a time step > 0 s"
        )));
    }
    let total = minutes * 60.0;
    if step > total {
        return Err(CmdError::Usage(format!(
            "--step {step}: longer than the {total} s simulated (--minutes {minutes})"
        )));
    }
    let n = (total / step).round();
    if n > MAX_ROWS {
        return Err(CmdError::Usage(format!(
            "--step {step} over --minutes {minutes} gives {n} rows (at most {MAX_ROWS})"
        )));
    }
    Ok(n as usize)
}

/// Simulates the step from `from` to `to` and calls `row` for t = 0 and after every step.
pub fn simulate(
    params: &AdaptationParams,
    from: Field,
    to: Field,
    steps: usize,
    step_s: f64,
    mut row: impl FnMut(Row) -> Result<(), CmdError>,
) -> Result<AdaptationState, CmdError> {
    let usage = |e: mesopic_pipeline::PipelineError| CmdError::Usage(e.to_string());
    let mut state = AdaptationState::adapted_to(params, from.y, from.r).map_err(usage)?;
    let goal = Thresholds::uniform_field(params, to.y, to.r).map_err(usage)?;
    row(Row {
        t_s: 0.0,
        goal,
        state: state.thresholds(),
    })?;
    for i in 1..=steps {
        state.advance(params, goal, step_s);
        row(Row {
            t_s: i as f64 * step_s,
            goal,
            state: state.thresholds(),
        })?;
    }
    Ok(state)
}

/// Formats seconds without float noise (0.1 * 3 prints as 0.3).
fn format_t(t: f64) -> String {
    let rounded = (t * 1e9).round() / 1e9;
    format!("{rounded}")
}

/// The CSV header of cli.md.
pub const CSV_HEADER: &str = "t_s,goal_cones,goal_rods,l_cones,l_rods";

/// A threshold in scientific notation with 10 significant digits, trailing zeros trimmed
/// (2.465 * 0.01 / 40 prints as 6.1625e-4, not 6.162499999999999e-4).
fn format_sci(v: f64) -> String {
    let full = format!("{v:.9e}");
    match full.split_once('e') {
        Some((mantissa, exp)) if mantissa.contains('.') => {
            let m = mantissa.trim_end_matches('0').trim_end_matches('.');
            format!("{m}e{exp}")
        }
        _ => full,
    }
}

/// One CSV line (no newline).
pub fn csv_line(r: &Row) -> String {
    format!(
        "{},{},{},{},{}",
        format_t(r.t_s),
        format_sci(r.goal.cones),
        format_sci(r.goal.rods),
        format_sci(r.state.cones),
        format_sci(r.state.rods)
    )
}

/// Runs `mesopic adaptation`.
pub fn run(args: &AdaptationArgs) -> Result<(), CmdError> {
    let from = parse_field("--from", &args.from)?;
    let to = parse_field("--to", &args.to)?;
    let minutes = parse_number("--minutes", &args.minutes)?;
    let step = parse_number("--step", &args.step)?;
    let steps = check_duration(minutes, step)?;
    let params = AdaptationParams::default();
    match args.csv.as_deref() {
        Some(path) => {
            let (mut out, name): (Box<dyn Write>, String) = if path == "-" {
                (Box::new(std::io::stdout().lock()), "stdout".into())
            } else {
                let f = std::fs::File::create(path)
                    .map_err(|e| CmdError::Runtime(format!("--csv {path}: {e}")))?;
                (Box::new(f), path.to_string())
            };
            let mut out = std::io::BufWriter::new(&mut out);
            let io = |e: std::io::Error| CmdError::Runtime(format!("writing {name}: {e}"));
            writeln!(out, "{CSV_HEADER}").map_err(io)?;
            simulate(&params, from, to, steps, step, |r| {
                writeln!(out, "{}", csv_line(&r)).map_err(io)
            })?;
            out.flush().map_err(io)?;
        }
        None => {
            let mut first: Option<Row> = None;
            let mut settled: [Option<f64>; 2] = [None, None];
            simulate(&params, from, to, steps, step, |r| {
                first.get_or_insert(r);
                for (k, (l, g)) in [(r.state.cones, r.goal.cones), (r.state.rods, r.goal.rods)]
                    .iter()
                    .enumerate()
                {
                    let near = (l.log10() - g.log10()).abs() <= SETTLED_LOG10;
                    match (near, settled[k]) {
                        (true, None) => settled[k] = Some(r.t_s),
                        (false, Some(_)) => settled[k] = None,
                        _ => {}
                    }
                }
                Ok(())
            })?;
            let Some(start) = first else {
                return Err(CmdError::Runtime("the simulation produced no row".into()));
            };
            for (k, (name, unit)) in [("cones", "cd/m^2"), ("rods", "scotopic cd/m^2")]
                .iter()
                .enumerate()
            {
                let (l0, g) = if k == 0 {
                    (start.state.cones, start.goal.cones)
                } else {
                    (start.state.rods, start.goal.rods)
                };
                let when = match settled[k] {
                    Some(t) => format!(
                        "within {SETTLED_LOG10} log10 of it after {:.1} min",
                        t / 60.0
                    ),
                    None => format!("not within {SETTLED_LOG10} log10 of it by {minutes} min"),
                };
                println!("{name}: threshold {l0:.4e} -> goal {g:.4e} {unit}, {when}");
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_parse_and_bad_ones_are_usage_errors() {
        assert_eq!(
            parse_field("--from", "1e4").unwrap(),
            Field { y: 1e4, r: None }
        );
        assert_eq!(
            parse_field("--to", "0.01:0.03").unwrap(),
            Field {
                y: 0.01,
                r: Some(0.03)
            }
        );
        for bad in [
            "", "abc", "0", "-1", "NaN", "inf", "1:0", "1:x", "1:2:3", "1:",
        ] {
            let e = parse_field("--from", bad).unwrap_err();
            assert_eq!(e.exit_code(), 2, "{bad}");
            assert!(!e.to_string().contains('\n'));
        }
    }

    #[test]
    fn durations_are_checked() {
        assert_eq!(check_duration(1.0, 1.0).unwrap(), 60);
        assert_eq!(check_duration(0.5, 0.1).unwrap(), 300);
        for (m, s) in [
            (0.0, 1.0),
            (-1.0, 1.0),
            (f64::NAN, 1.0),
            (1.0, 0.0),
            (1.0, -2.0),
            (1.0, 61.0),
        ] {
            assert_eq!(check_duration(m, s).unwrap_err().exit_code(), 2, "{m} {s}");
        }
        assert!(check_duration(1e6, 1e-3).is_err());
        assert_eq!(parse_number("--step", "abc").unwrap_err().exit_code(), 2);
        assert_eq!(parse_number("--step", " 0.5").unwrap(), 0.5);
    }

    #[test]
    fn table_starts_adapted_and_moves_to_the_goal() {
        let params = AdaptationParams::default();
        let mut rows = Vec::new();
        simulate(
            &params,
            Field { y: 1e4, r: None },
            Field { y: 1e-2, r: None },
            600,
            1.0,
            |r| {
                rows.push(r);
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(rows.len(), 601);
        assert_eq!(rows[0].t_s, 0.0);
        // Adapted to 1e4: l_cones = 1e4 / 40 = 250; goal 1e-2 / 40 = 2.5e-4.
        assert_eq!(rows[0].state.cones, 250.0);
        assert_eq!(rows[0].goal.cones, 2.5e-4);
        assert_eq!(csv_line(&rows[0]), "0,2.5e-4,6.1625e-4,2.5e2,6.25e-2");
        assert_eq!(rows[600].t_s, 600.0);
        // Ten minutes later the cones are within 0.1 decades, the rods are not.
        let last = rows[600];
        assert!((last.state.cones / last.goal.cones).log10().abs() < 0.1);
        assert!((last.state.rods / last.goal.rods).log10().abs() > 0.5);
        assert_eq!(format_t(0.1 * 3.0), "0.3");
        assert_eq!(format_sci(1.0), "1e0");
        assert_eq!(format_sci(-2.5e-7), "-2.5e-7");
    }
}
