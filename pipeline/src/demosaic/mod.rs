//! RGBP demosaicing (paper section 3.1).

pub mod median;
