//! # mesopic-calibration
//!
//! Every number that depends on a sensor, a display or a viewer: calibration files, spectral
//! tables, and the offline fits that produce them.
//!
//! - [`format`]: the calibration TOML (`[sensor]`, `[display]`, `[viewer]`), validated on load;
//!   [`Calibration::default`] is the paper's Appendix 2 pair (Kodak TRUESENSE sensor, Apple
//!   Cinema HD display). The format is documented in `calibration/README.md`.
//! - [`spectra`]: 1 nm curves over 400..=700 nm, the spectral CSV loader, the built-in tables
//!   ([`Spectra::builtin`]) and Planck's law.
//! - [`fit`]: `A = r_e pinv(r_s)` (Eq. 7), the display matrix M (Eq. 9), the Luther-Ives
//!   residual, the absolute scale.
//! - [`response`]: Debevec & Malik 1997 response recovery from a bracket.
//! - [`sensor`]: the simulated RGBP sensor used by the virtual camera.
//! - [`linalg`]: the small f64 linear algebra behind the fits.

pub mod error;
pub mod fit;
pub mod format;
pub mod linalg;
pub mod response;
pub mod scene;
pub mod sensor;
pub mod spectra;

pub use error::CalibrationError;
pub use fit::{
    absolute_scale, fit_display_matrix, fit_rgbp_to_lmsr, luther_ives_residual, IlluminantResidual,
    LutherIvesReport,
};
pub use format::{
    Calibration, DisplayCalibration, PartialCalibration, PupilModel, Response, ResponseLut,
    SensorCalibration, TransferFunction, ViewerCalibration,
};
pub use response::{recover_response, recover_response_mosaic, ResponseCurve, ResponseParams};
pub use sensor::{Optics, SimulatedSensor};
pub use spectra::{planck_radiance, Curve, Spectra, SpectralTable};
