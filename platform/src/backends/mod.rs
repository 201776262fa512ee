//! Camera and GPIO backends, each behind its own cargo feature, plus the pure parsing code they
//! share (compiled in every build so its tests run everywhere).

#[cfg(feature = "aravis")]
pub mod aravis;
pub mod formats;
#[cfg(feature = "gpio")]
pub mod gpio_cdev;
#[cfg(feature = "libcamera")]
pub mod libcamera;
pub mod pfnc;
#[cfg(feature = "v4l2")]
pub mod v4l2;
