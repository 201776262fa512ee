//! The perceptual model (paper sections 4-6, Appendix 1): Purkinje shift, adaptation, scaling.
