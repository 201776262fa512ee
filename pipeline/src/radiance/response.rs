//! The camera response as the merge uses it: per channel, how a sensor DN (black level already
//! subtracted) maps to a relative exposure (`g^-1` of Debevec & Malik 1997), plus the hat
//! weight that says how much a DN is trusted.
//!
//! [`Response`] is a plain struct: the calibration crate fills it from its files (a LUT per
//! channel class recovered offline from a bracketed chart, or the linear default of a
//! machine-vision sensor); nothing here parses anything.

use crate::cfa::Channel;
use crate::error::PipelineError;

/// How one channel's DN becomes a relative exposure.
#[derive(Debug, Clone, PartialEq)]
pub enum Linearisation {
    /// The DN is already proportional to exposure (the default for machine-vision sensors once
    /// the black level is subtracted): `lin(z) = z`.
    Linear,
    /// `lin(z) = lut[z]`: one entry per DN `0..=max_dn`, finite, non-negative, non-decreasing,
    /// in any fixed unit (the calibration's absolute scale brings it to cd/m^2 later).
    Lut(Vec<f32>),
}

/// The per-channel linearisation of a sensor, in plane order R, G, B, P.
///
/// `max_dn` is the saturation level after black subtraction, `white_level - black_level`: a DN
/// at (or, in bad data, above) it is treated as clipped and given weight 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Response {
    /// Saturation DN (`white_level - black_level`), at least 2 so that the hat has an inside.
    pub max_dn: u16,
    /// The linearisation of each channel, indexed by [`Channel::index`].
    pub channels: [Linearisation; 4],
}

impl Response {
    /// A linear response on every channel, saturating at `max_dn`.
    pub fn linear(max_dn: u16) -> Result<Response, PipelineError> {
        let r = Response {
            max_dn,
            channels: std::array::from_fn(|_| Linearisation::Linear),
        };
        r.validate()?;
        Ok(r)
    }

    /// A LUT on every channel (`luts[c]` for channel index `c`), checked.
    pub fn from_luts(max_dn: u16, luts: [Vec<f32>; 4]) -> Result<Response, PipelineError> {
        let r = Response {
            max_dn,
            channels: luts.map(Linearisation::Lut),
        };
        r.validate()?;
        Ok(r)
    }

    /// A LUT on every channel from a function `(channel, dn) -> relative exposure`, sampled at
    /// every DN `0..=max_dn` and checked: e.g. a calibration table interpolated at
    /// `dn + black_level`. Built once at setup, never per frame.
    pub fn from_fn(
        max_dn: u16,
        f: impl Fn(Channel, u16) -> f32,
    ) -> Result<Response, PipelineError> {
        let luts = Channel::ALL.map(|c| (0..=max_dn).map(|z| f(c, z)).collect());
        Response::from_luts(max_dn, luts)
    }

    /// Checks the invariants the merge relies on: `max_dn >= 2`, and every LUT has exactly
    /// `max_dn + 1` finite, non-negative, non-decreasing entries with a positive last entry.
    pub fn validate(&self) -> Result<(), PipelineError> {
        if self.max_dn < MIN_MAX_DN {
            return Err(PipelineError::value(
                "response.max_dn",
                format!(
                    "{}; the saturation DN must be at least {MIN_MAX_DN} (white level minus \
                     black level)",
                    self.max_dn
                ),
            ));
        }
        for c in Channel::ALL {
            let Linearisation::Lut(lut) = &self.channels[c.index()] else {
                continue;
            };
            let want = self.max_dn as usize + 1;
            if lut.len() != want {
                return Err(PipelineError::value(
                    "response.lut",
                    format!(
                        "channel {}: {} entries, but DN 0..={} needs {want}",
                        c.letter(),
                        lut.len(),
                        self.max_dn
                    ),
                ));
            }
            if let Some(z) = lut.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
                return Err(PipelineError::value(
                    "response.lut",
                    format!(
                        "channel {}: entry {z} is {}; expected a finite non-negative exposure",
                        c.letter(),
                        lut[z]
                    ),
                ));
            }
            if let Some(z) = lut.windows(2).position(|w| w[1] < w[0]) {
                return Err(PipelineError::value(
                    "response.lut",
                    format!(
                        "channel {}: entry {} ({}) is below entry {z} ({}); the response must \
                         be monotonic",
                        c.letter(),
                        z + 1,
                        lut[z + 1],
                        lut[z]
                    ),
                ));
            }
            if lut[want - 1] <= 0.0 {
                return Err(PipelineError::value(
                    "response.lut",
                    format!(
                        "channel {}: the saturation entry is 0; a response must rise",
                        c.letter()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `g^-1(dn)` for channel `c`; DNs above `max_dn` read as `max_dn`.
    #[inline]
    pub fn lin(&self, c: Channel, dn: u16) -> f32 {
        let z = dn.min(self.max_dn);
        match &self.channels[c.index()] {
            Linearisation::Linear => z as f32,
            Linearisation::Lut(lut) => lut[z as usize],
        }
    }
}

/// Why 2: with `max_dn = 1` every DN is either black or saturated and the hat is zero
/// everywhere, so no pixel could ever be measured.
const MIN_MAX_DN: u16 = 2;

/// The merge's hat weight of a DN: the triangle of Debevec & Malik 1997 (their `w(z)`),
/// `min(z, max_dn - z)`, so 0 at black (`z = 0`) and at saturation (`z >= max_dn`), rising
/// linearly to its peak `max_dn / 2` at mid-scale. Only ratios of weights matter, so it is left
/// unnormalised. DNs above `max_dn` are clipped data and weigh 0.
///
/// Why a triangle: it is Debevec's choice, it is exactly zero at both ends (so a DN that was
/// clipped or lost in black never leaks into the average), and weight times relative rounding
/// error (`w(z) * 0.5 / z <= 0.5`) stays bounded, so dim samples cannot spoil a good one.
#[inline]
pub fn hat_weight(dn: u16, max_dn: u16) -> f32 {
    let z = dn.min(max_dn) as f32;
    let m = max_dn as f32;
    let w = m - z;
    if z < w {
        z
    } else {
        w
    }
}
