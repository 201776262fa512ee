//! # mesopic-calibration
//!
//! Every number that depends on a sensor, a display or a viewer: calibration files, spectral
//! tables, and the offline fits that produce them.
