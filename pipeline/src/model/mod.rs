//! The perceptual model (paper sections 4-6, Appendix 1): Purkinje shift, adaptation, scaling.
//!
//! - [`pupil`]: pupil diameter and area from the adapting luminance, trolands;
//! - [`purkinje`]: the rod-induced LMS shift of Appendix 1 (Eq. 27-32) with rod saturation;
//! - [`adaptation`]: the viewer's thresholds, the goal histogram (Eq. 17-19) and the time step
//!   (Eq. 12-16, 20);
//! - [`goal_stats`]: the goal histograms of a whole frame, sampled, vectorised and banded;
//! - [`scaling`]: the scaling functions `s-` and `s+` (Eq. 21-24).
//!
//! Where these read the paper differently from `model.md`, `docs/model.md` says so and why.

pub mod adaptation;
pub mod goal_stats;
pub mod pupil;
pub mod purkinje;
pub mod scaling;

pub use adaptation::{
    AdaptationParams, AdaptationReport, AdaptationState, Class, ClassParams, GoalHistogram,
    Thresholds,
};
pub use pupil::PupilModel;
pub use purkinje::{Purkinje, PurkinjeParams, RodSaturation};
pub use scaling::{Scaling, ScalingParams};
