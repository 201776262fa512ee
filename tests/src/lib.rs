//! # mesopic-tests
//!
//! End-to-end tests of mesopic (in `tests/tests/`) and the scene generators they share: known
//! full-resolution RGBP scenes (flat fields, a resolution chart) and their mosaics; and the
//! scratch folders of every test crate of the workspace ([`scratch`]).

pub mod scenes;
pub mod scratch;
