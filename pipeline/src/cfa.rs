//! Colour filter array layouts as data.
//!
//! A [`CfaTile`] is the repeating tile of the sensor's filter mosaic, 2x2 or 4x4, given row-major
//! from the first pixel read out. The four GenICam PFNC "Sparse Color Filter #1" phases are
//! built in (`SCF1WBWG`, `SCF1WGWB`, `SCF1WRWG`, `SCF1WGWR`; W = panchromatic = P): a Bayer
//! arrangement of 2x2 cells, each cell a P/colour checkerboard `P X / X P`. Any other tile is 16
//! (or 4) letters of R, G, B, P.

use crate::error::PipelineError;
use std::fmt;

/// A sensor channel. The index is the plane order everywhere: R, G, B, P.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    R = 0,
    G = 1,
    B = 2,
    P = 3,
}

impl Channel {
    /// All channels in plane order.
    pub const ALL: [Channel; 4] = [Channel::R, Channel::G, Channel::B, Channel::P];
    /// The colour channels (the ones restored from P in the paper's step 5).
    pub const COLOURS: [Channel; 3] = [Channel::R, Channel::G, Channel::B];

    /// Plane index (R=0, G=1, B=2, P=3).
    pub fn index(self) -> usize {
        self as usize
    }
    /// The letter used in tile strings.
    pub fn letter(self) -> char {
        match self {
            Channel::R => 'R',
            Channel::G => 'G',
            Channel::B => 'B',
            Channel::P => 'P',
        }
    }
    fn from_letter(c: char) -> Option<Channel> {
        match c.to_ascii_uppercase() {
            'R' => Some(Channel::R),
            'G' => Some(Channel::G),
            'B' => Some(Channel::B),
            'P' | 'W' => Some(Channel::P),
            _ => None,
        }
    }
}

/// The repeating tile of a colour filter array.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CfaTile {
    size: usize,
    sites: [Channel; 16],
}

/// The PFNC names of the Sparse Color Filter #1 phases, with the colour of each 2x2 cell
/// (top-left, top-right, bottom-left, bottom-right).
const PFNC_PHASES: [(&str, [Channel; 4]); 4] = {
    use Channel::*;
    [
        ("SCF1WBWG", [B, G, G, R]),
        ("SCF1WGWB", [G, B, R, G]),
        ("SCF1WRWG", [R, G, G, B]),
        ("SCF1WGWR", [G, R, B, G]),
    ]
};

impl CfaTile {
    /// The default tile: SCF1WGWR, `PGPR / GPRP / PBPG / BPGP` (Kumar et al.'s figure, believed
    /// to be the Bobcat IGV-B1320T's readout).
    pub fn default_sparse() -> CfaTile {
        Self::parse("SCF1WGWR").expect("built-in phase is valid")
    }

    /// Parses a PFNC phase name (`SCF1WGWR`, ...) or a tile of 16 or 4 letters R/G/B/P (W is
    /// taken as P), row-major from the first pixel read out. Separators `/`, `,`, `_`, spaces
    /// are ignored. A tile lacking one of R, G, B, P is rejected.
    pub fn parse(text: &str) -> Result<CfaTile, PipelineError> {
        let upper = text.trim().to_ascii_uppercase();
        if let Some((_, cells)) = PFNC_PHASES.iter().find(|(name, _)| *name == upper) {
            let mut sites = [Channel::P; 16];
            for y in 0..4 {
                for x in 0..4 {
                    let cell = cells[(y / 2) * 2 + x / 2];
                    // Each 2x2 cell is a P/colour checkerboard starting with P.
                    sites[y * 4 + x] = if (x + y) % 2 == 0 { Channel::P } else { cell };
                }
            }
            return Ok(CfaTile { size: 4, sites });
        }
        let letters: Vec<char> = upper
            .chars()
            .filter(|c| !matches!(c, '/' | ',' | '_' | ' '))
            .collect();
        let size = match letters.len() {
            16 => 4,
            4 => 2,
            n => {
                return Err(PipelineError::Cfa(format!(
                    "{text:?} has {n} letters; expected a PFNC name (SCF1WBWG, SCF1WGWB, \
                     SCF1WRWG, SCF1WGWR), 16 letters (4x4 tile) or 4 letters (2x2 tile) of R, G, B, P"
                )))
            }
        };
        let mut sites = [Channel::P; 16];
        for (i, &c) in letters.iter().enumerate() {
            sites[i] = Channel::from_letter(c).ok_or_else(|| {
                PipelineError::Cfa(format!(
                    "{text:?}: letter {c:?} at position {} is not one of R, G, B, P",
                    i + 1
                ))
            })?;
        }
        let tile = CfaTile { size, sites };
        for ch in Channel::ALL {
            if tile.count(ch) == 0 {
                return Err(PipelineError::Cfa(format!(
                    "{text:?} has no {} site; a tile needs R, G, B and P",
                    ch.letter()
                )));
            }
        }
        Ok(tile)
    }

    /// Tile width and height (2 or 4).
    pub fn size(&self) -> usize {
        self.size
    }

    /// The channel sampled at image position (x, y).
    #[inline]
    pub fn channel_at(&self, x: usize, y: usize) -> Channel {
        // Tiles are 2x2 or 4x4: a mask replaces the (slow, run-time) modulo.
        let m = self.size - 1;
        self.sites[(y & m) * self.size + (x & m)]
    }

    /// How many sites of channel `c` one tile holds.
    pub fn count(&self, c: Channel) -> usize {
        self.sites[..self.size * self.size]
            .iter()
            .filter(|&&s| s == c)
            .count()
    }

    /// The PFNC name if this tile is one of the built-in phases.
    pub fn pfnc_name(&self) -> Option<&'static str> {
        PFNC_PHASES
            .iter()
            .map(|(name, _)| *name)
            .find(|name| CfaTile::parse(name).map(|t| t == *self).unwrap_or(false))
    }
}

impl Default for CfaTile {
    fn default() -> Self {
        Self::default_sparse()
    }
}

impl fmt::Display for CfaTile {
    /// Row-major letters with `/` between rows, e.g. `PGPR/GPRP/PBPG/BPGP`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for y in 0..self.size {
            if y > 0 {
                f.write_str("/")?;
            }
            for x in 0..self.size {
                write!(f, "{}", self.channel_at(x, y).letter())?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pfnc_phases_match_the_model_notes() {
        assert_eq!(
            CfaTile::parse("SCF1WBWG").unwrap().to_string(),
            "PBPG/BPGP/PGPR/GPRP"
        );
        assert_eq!(
            CfaTile::parse("SCF1WGWR").unwrap().to_string(),
            "PGPR/GPRP/PBPG/BPGP"
        );
        assert_eq!(CfaTile::default().pfnc_name(), Some("SCF1WGWR"));
        for (name, _) in PFNC_PHASES {
            let t = CfaTile::parse(name).unwrap();
            assert_eq!(t.count(Channel::P), 8, "{name}");
            assert_eq!(t.count(Channel::G), 4, "{name}");
            assert_eq!(t.count(Channel::R), 2, "{name}");
            assert_eq!(t.count(Channel::B), 2, "{name}");
            // P sites are the checkerboard of even x + y.
            for y in 0..4 {
                for x in 0..4 {
                    assert_eq!(t.channel_at(x, y) == Channel::P, (x + y) % 2 == 0);
                }
            }
            // The first row is W X W Y as the name says.
            let first: String = (0..4).map(|x| t.channel_at(x, 0).letter()).collect();
            assert_eq!(first, name[4..].replace('W', "P"));
        }
    }

    #[test]
    fn letter_tiles_parse_and_round_trip() {
        let t = CfaTile::parse("pgpr/gprp/pbpg/bpgp").unwrap();
        assert_eq!(t, CfaTile::default());
        let t2 = CfaTile::parse("RGBW").unwrap();
        assert_eq!(t2.size(), 2);
        assert_eq!(t2.channel_at(3, 1), Channel::P);
        assert_eq!(CfaTile::parse(&t2.to_string()).unwrap(), t2);
    }

    #[test]
    fn bad_tiles_are_rejected_with_a_reason() {
        let e = CfaTile::parse("PGPGGPGPPGPGGPGP").unwrap_err().to_string();
        assert!(e.contains("no R site"), "{e}");
        let e = CfaTile::parse("RGB").unwrap_err().to_string();
        assert!(e.contains("3 letters"), "{e}");
        let e = CfaTile::parse("RGBX").unwrap_err().to_string();
        assert!(e.contains("'X'"), "{e}");
        assert!(CfaTile::parse("").is_err());
    }
}
