//! The calibration crate's error type: every problem names where it is (file, key or line and
//! column, or the fit) and what was expected, so that a tool can print it as one line.

use std::fmt;

/// An error from loading a calibration file or spectral table, or from a fit.
#[derive(Debug, Clone, PartialEq)]
pub enum CalibrationError {
    /// A file could not be read.
    Io { path: String, detail: String },
    /// A calibration TOML is malformed: `origin` names the file, `key` the dotted key path
    /// (`sensor.a`), or is empty when the problem is not at one key (a syntax error).
    Toml {
        origin: String,
        key: String,
        detail: String,
    },
    /// A spectral CSV is malformed: `line` is 1-based in the file, `column` the column's name.
    Csv {
        origin: String,
        line: Option<usize>,
        column: Option<String>,
        detail: String,
    },
    /// A fit cannot be computed from its inputs (singular system, bad parameter, ...).
    Fit { what: &'static str, detail: String },
}

impl CalibrationError {
    pub(crate) fn toml(origin: &str, key: impl Into<String>, detail: impl Into<String>) -> Self {
        CalibrationError::Toml {
            origin: origin.to_string(),
            key: key.into(),
            detail: detail.into(),
        }
    }
    pub(crate) fn csv(
        origin: &str,
        line: Option<usize>,
        column: Option<&str>,
        detail: impl Into<String>,
    ) -> Self {
        CalibrationError::Csv {
            origin: origin.to_string(),
            line,
            column: column.map(str::to_string),
            detail: detail.into(),
        }
    }
    pub(crate) fn fit(what: &'static str, detail: impl Into<String>) -> Self {
        CalibrationError::Fit {
            what,
            detail: detail.into(),
        }
    }
}

impl fmt::Display for CalibrationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CalibrationError::Io { path, detail } => write!(f, "{path}: {detail}"),
            CalibrationError::Toml {
                origin,
                key,
                detail,
            } => {
                if key.is_empty() {
                    write!(f, "{origin}: {detail}")
                } else {
                    write!(f, "{origin}: {key}: {detail}")
                }
            }
            CalibrationError::Csv {
                origin,
                line,
                column,
                detail,
            } => {
                write!(f, "{origin}")?;
                if let Some(line) = line {
                    write!(f, ": line {line}")?;
                }
                if let Some(column) = column {
                    write!(f, ", column {column:?}")?;
                }
                write!(f, ": {detail}")
            }
            CalibrationError::Fit { what, detail } => write!(f, "{what}: {detail}"),
        }
    }
}

impl std::error::Error for CalibrationError {}
