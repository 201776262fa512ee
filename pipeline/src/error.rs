//! The pipeline's error type: one variant per kind of bad input, each with the field and what
//! was expected, so that tools can print one clear line and exit with code 2.

use std::fmt;

/// An error from constructing or running a pipeline stage.
#[derive(Debug, Clone, PartialEq)]
pub enum PipelineError {
    /// A dimension, stride or buffer length does not fit: `field` says which, `detail` how.
    Geometry { field: &'static str, detail: String },
    /// A CFA tile description is malformed.
    Cfa(String),
    /// A sample or parameter value is outside its allowed range.
    Value { field: &'static str, detail: String },
}

impl PipelineError {
    pub(crate) fn geometry(field: &'static str, detail: impl Into<String>) -> Self {
        PipelineError::Geometry {
            field,
            detail: detail.into(),
        }
    }
    pub(crate) fn value(field: &'static str, detail: impl Into<String>) -> Self {
        PipelineError::Value {
            field,
            detail: detail.into(),
        }
    }
}

impl fmt::Display for PipelineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PipelineError::Geometry { field, detail } => write!(f, "{field}: {detail}"),
            PipelineError::Cfa(detail) => write!(f, "CFA tile: {detail}"),
            PipelineError::Value { field, detail } => write!(f, "{field}: {detail}"),
        }
    }
}

impl std::error::Error for PipelineError {}
