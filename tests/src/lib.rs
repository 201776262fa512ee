//! # mesopic-tests
//!
//! End-to-end tests of mesopic (in `tests/tests/`) and the scene generators they share: known
//! full-resolution RGBP scenes (flat fields, a resolution chart) and their mosaics.

pub mod scenes;
