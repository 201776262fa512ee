//! File formats of the command-line tools: raw stills in, four-channel images out. Not on the
//! per-frame path; every error names the file and what was expected.

pub mod four;
pub mod raw;
