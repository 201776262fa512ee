//! The letters of the resolution chart: the ten Sloan optotype letters (C D H K N O R S V Z,
//! the letters of clinical acuity charts) plus E, as 5x7 bitmaps of this project's own drawing.
//! A glyph is seven rows of five bits, the most significant of the five bits on the left.

/// The letters, in the order of [`GLYPHS`].
pub const LETTERS: &[u8; 11] = b"CDHKNORSVZE";

/// One 5x7 bitmap per letter of [`LETTERS`].
pub const GLYPHS: [[u8; 7]; 11] = [
    // C
    [
        0b01110, 0b10001, 0b10000, 0b10000, 0b10000, 0b10001, 0b01110,
    ],
    // D
    [
        0b11110, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b11110,
    ],
    // H
    [
        0b10001, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001,
    ],
    // K
    [
        0b10001, 0b10010, 0b10100, 0b11000, 0b10100, 0b10010, 0b10001,
    ],
    // N
    [
        0b10001, 0b10001, 0b11001, 0b10101, 0b10011, 0b10001, 0b10001,
    ],
    // O
    [
        0b01110, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110,
    ],
    // R
    [
        0b11110, 0b10001, 0b10001, 0b11110, 0b10100, 0b10010, 0b10001,
    ],
    // S
    [
        0b01111, 0b10000, 0b10000, 0b01110, 0b00001, 0b00001, 0b11110,
    ],
    // V
    [
        0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01010, 0b00100,
    ],
    // Z
    [
        0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b10000, 0b11111,
    ],
    // E
    [
        0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b11111,
    ],
];

/// Whether glyph `g` is ink at cell coordinates (u, v) in [0, 1) x [0, 1) of its 5x7 box.
#[inline]
pub fn ink(g: usize, u: f64, v: f64) -> bool {
    if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
        return false;
    }
    let col = (u * 5.0) as usize;
    let row = (v * 7.0) as usize;
    GLYPHS[g][row] & (0b10000 >> col) != 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn glyphs_are_distinct_and_fit_five_columns() {
        for (i, a) in GLYPHS.iter().enumerate() {
            assert!(a.iter().all(|r| *r < 32), "{}", LETTERS[i] as char);
            for b in &GLYPHS[i + 1..] {
                assert_ne!(a, b);
            }
        }
        // H: the crossbar is row 3, the stems columns 0 and 4.
        let h = LETTERS.iter().position(|&c| c == b'H').unwrap();
        assert!(ink(h, 0.5, 3.5 / 7.0) && !ink(h, 0.5, 0.5 / 7.0) && ink(h, 0.9, 0.1));
        assert!(!ink(h, 1.0, 0.5) && !ink(h, -0.1, 0.5));
    }
}
