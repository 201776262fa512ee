//! The paper's denoiser: an exact 7x7 median (radius 3) of one plane. (Being written.)
