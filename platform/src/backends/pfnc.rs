//! GenICam PFNC pixel formats the camera backends can deliver to the pipeline: the code and name
//! of each, its bit depth and packing, the colour-filter tile of the Sparse Color Filter #1
//! (`SCF1*`) formats, and the unpacking of one frame's bytes into the caller's 16-bit samples.
//!
//! Pure code with no system library, compiled in every build so its tests run everywhere; the
//! Aravis backend (feature `aravis`) uses it on the bytes of its stream buffers.
//!
//! Codes are the PFNC 2.x values (the GigE Vision GVSP pixel-format field). Packings:
//! - 8-bit formats: one byte per sample;
//! - 10/12/14/16-bit unpacked formats: one little-endian `u16` per sample, value in the low bits;
//! - PFNC `p` formats (`Mono10p`, `Mono12p`, `SCF1*10p`, `SCF1*12p`): a little-endian bit stream,
//!   the first sample in the lowest bits of the first byte;
//! - GigE Vision's legacy `Mono12Packed`: two samples in three bytes, the middle byte holding the
//!   low nibbles (first sample's in bits 0..3).
//!
//! Formats the CFA pipeline cannot use (Bayer, RGB, YUV: no panchromatic sites) are unknown here,
//! so a backend asked for one fails with a clear error naming it.

use mesopic_pipeline::CfaTile;

/// How the samples of a format lie in the bytes of a row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Packing {
    /// One byte per sample.
    U8,
    /// One little-endian `u16` per sample.
    U16Le,
    /// PFNC `p` packing: a little-endian bit stream of `bit_depth`-bit samples.
    LsbBits,
    /// GigE Vision `Mono12Packed`: 3 bytes per 2 samples, high bits first.
    Gev12Packed,
}

/// One pixel format the backends understand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelLayout {
    /// The PFNC name, e.g. `Mono12` or `SCF1WGWR16`.
    pub name: &'static str,
    /// The PFNC code (the GVSP pixel-format field).
    pub code: u32,
    /// Significant bits per sample.
    pub bit_depth: u8,
    /// How samples are stored.
    pub packing: Packing,
    /// For `SCF1*` formats, the PFNC phase name of the tile (`SCF1WGWR`, ...); `None` for mono
    /// formats, whose tile the caller knows from the camera's calibration.
    pub scf1_phase: Option<&'static str>,
}

impl PixelLayout {
    /// Bytes of one row of `width` samples, without the camera's row padding.
    pub fn row_bytes(&self, width: usize) -> usize {
        match self.packing {
            Packing::U8 => width,
            Packing::U16Le => 2 * width,
            Packing::LsbBits | Packing::Gev12Packed => {
                (width * self.bit_depth as usize).div_ceil(8)
            }
        }
    }

    /// The colour-filter tile of the frames: the format's own for `SCF1*`, else `mono_tile` (the
    /// camera's mosaic, from its calibration).
    pub fn cfa(&self, mono_tile: CfaTile) -> CfaTile {
        match self.scf1_phase {
            // The four phase names are built into CfaTile::parse.
            Some(phase) => CfaTile::parse(phase).unwrap_or(mono_tile),
            None => mono_tile,
        }
    }

    /// Saturation DN of the format: all bits set.
    pub fn white_level(&self) -> u16 {
        ((1u32 << self.bit_depth) - 1) as u16
    }
}

/// Shorthand for the table below.
const fn layout(
    name: &'static str,
    code: u32,
    bit_depth: u8,
    packing: Packing,
    scf1_phase: Option<&'static str>,
) -> PixelLayout {
    PixelLayout {
        name,
        code,
        bit_depth,
        packing,
        scf1_phase,
    }
}

/// Every format understood, in order of preference when the caller does not name one: the
/// camera's own sparse CFA at the deepest bit depth first (the tile comes with the frame), then
/// mono at the deepest depth, unpacked before packed (cheaper to convert), 8-bit last.
pub const LAYOUTS: &[PixelLayout] = {
    use Packing::*;
    const WBWG: Option<&str> = Some("SCF1WBWG");
    const WGWB: Option<&str> = Some("SCF1WGWB");
    const WGWR: Option<&str> = Some("SCF1WGWR");
    const WRWG: Option<&str> = Some("SCF1WRWG");
    &[
        layout("SCF1WBWG16", 0x0110_006D, 16, U16Le, WBWG),
        layout("SCF1WGWB16", 0x0110_0074, 16, U16Le, WGWB),
        layout("SCF1WGWR16", 0x0110_007B, 16, U16Le, WGWR),
        layout("SCF1WRWG16", 0x0110_0082, 16, U16Le, WRWG),
        layout("SCF1WBWG14", 0x0110_006C, 14, U16Le, WBWG),
        layout("SCF1WGWB14", 0x0110_0073, 14, U16Le, WGWB),
        layout("SCF1WGWR14", 0x0110_007A, 14, U16Le, WGWR),
        layout("SCF1WRWG14", 0x0110_0081, 14, U16Le, WRWG),
        layout("SCF1WBWG12", 0x0110_006A, 12, U16Le, WBWG),
        layout("SCF1WGWB12", 0x0110_0071, 12, U16Le, WGWB),
        layout("SCF1WGWR12", 0x0110_0078, 12, U16Le, WGWR),
        layout("SCF1WRWG12", 0x0110_007F, 12, U16Le, WRWG),
        layout("SCF1WBWG12p", 0x010C_006B, 12, LsbBits, WBWG),
        layout("SCF1WGWB12p", 0x010C_0072, 12, LsbBits, WGWB),
        layout("SCF1WGWR12p", 0x010C_0079, 12, LsbBits, WGWR),
        layout("SCF1WRWG12p", 0x010C_0080, 12, LsbBits, WRWG),
        layout("SCF1WBWG10", 0x0110_0068, 10, U16Le, WBWG),
        layout("SCF1WGWB10", 0x0110_006F, 10, U16Le, WGWB),
        layout("SCF1WGWR10", 0x0110_0076, 10, U16Le, WGWR),
        layout("SCF1WRWG10", 0x0110_007D, 10, U16Le, WRWG),
        layout("SCF1WBWG10p", 0x010A_0069, 10, LsbBits, WBWG),
        layout("SCF1WGWB10p", 0x010A_0070, 10, LsbBits, WGWB),
        layout("SCF1WGWR10p", 0x010A_0077, 10, LsbBits, WGWR),
        layout("SCF1WRWG10p", 0x010A_007E, 10, LsbBits, WRWG),
        layout("SCF1WBWG8", 0x0108_0067, 8, U8, WBWG),
        layout("SCF1WGWB8", 0x0108_006E, 8, U8, WGWB),
        layout("SCF1WGWR8", 0x0108_0075, 8, U8, WGWR),
        layout("SCF1WRWG8", 0x0108_007C, 8, U8, WRWG),
        layout("Mono16", 0x0110_0007, 16, U16Le, None),
        layout("Mono14", 0x0110_0025, 14, U16Le, None),
        layout("Mono12", 0x0110_0005, 12, U16Le, None),
        layout("Mono12p", 0x010C_0047, 12, LsbBits, None),
        layout("Mono12Packed", 0x010C_0006, 12, Gev12Packed, None),
        layout("Mono10", 0x0110_0003, 10, U16Le, None),
        layout("Mono10p", 0x010A_0046, 10, LsbBits, None),
        layout("Mono8", 0x0108_0001, 8, U8, None),
    ]
};

/// The format with PFNC code `code`, if the pipeline can use it.
pub fn by_code(code: u32) -> Option<PixelLayout> {
    LAYOUTS.iter().copied().find(|l| l.code == code)
}

/// The format named `name` (PFNC spelling, case-insensitive), if the pipeline can use it.
pub fn by_name(name: &str) -> Option<PixelLayout> {
    let n = name.trim();
    LAYOUTS
        .iter()
        .copied()
        .find(|l| l.name.eq_ignore_ascii_case(n))
}

/// The preferred format among those a camera offers (`offered`, PFNC names), or a message
/// naming what it offers when none is usable.
pub fn choose<S: AsRef<str>>(offered: &[S]) -> Result<PixelLayout, String> {
    for l in LAYOUTS {
        if offered
            .iter()
            .any(|o| o.as_ref().eq_ignore_ascii_case(l.name))
        {
            return Ok(*l);
        }
    }
    let names: Vec<&str> = offered.iter().map(|o| o.as_ref()).collect();
    Err(format!(
        "the camera offers pixel formats {names:?}, none of which the RGBP pipeline can use \
         (it needs Mono8/10/12/14/16, Mono10p/12p/12Packed or a Sparse Color Filter #1 SCF1* \
         format: Bayer and colour formats have no panchromatic sites)"
    ))
}

/// Unpacks a `width` x `height` frame of `layout` from `src` (rows `stride` bytes apart) into
/// `dst` (row-major, `width * height` samples). Fails, touching nothing, if `src` is too short
/// for the geometry, `stride` is shorter than a row, or `dst` is not `width * height` long.
/// Allocates nothing.
pub fn unpack(
    layout: &PixelLayout,
    src: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    dst: &mut [u16],
) -> Result<(), String> {
    let row = layout.row_bytes(width);
    if dst.len() != width * height {
        return Err(format!(
            "destination holds {} samples, the frame is {width}x{height}",
            dst.len()
        ));
    }
    if stride < row {
        return Err(format!(
            "row stride {stride} bytes is shorter than a {width}-sample {} row ({row} bytes)",
            layout.name
        ));
    }
    if height > 0 && src.len() < (height - 1) * stride + row {
        return Err(format!(
            "{} frame {width}x{height} needs {} bytes, the buffer holds {}",
            layout.name,
            (height - 1) * stride + row,
            src.len()
        ));
    }
    if layout.packing == Packing::Gev12Packed && !width.is_multiple_of(2) {
        return Err(format!(
            "Mono12Packed rows pack samples in pairs; width {width} is odd"
        ));
    }
    for (y, out) in dst.chunks_exact_mut(width.max(1)).take(height).enumerate() {
        let s = &src[y * stride..y * stride + row];
        unpack_row(layout, s, out);
    }
    Ok(())
}

/// Unpacks one row (`s` is exactly [`PixelLayout::row_bytes`] long for `out.len()` samples).
fn unpack_row(layout: &PixelLayout, s: &[u8], out: &mut [u16]) {
    match layout.packing {
        Packing::U8 => {
            for (o, &b) in out.iter_mut().zip(s) {
                *o = b as u16;
            }
        }
        Packing::U16Le => {
            // Bits above the depth are noise on some cameras: mask them off.
            let mask = layout.white_level();
            for (o, b) in out.iter_mut().zip(s.chunks_exact(2)) {
                *o = u16::from_le_bytes([b[0], b[1]]) & mask;
            }
        }
        Packing::Gev12Packed => {
            for (o, b) in out.chunks_exact_mut(2).zip(s.chunks_exact(3)) {
                o[0] = ((b[0] as u16) << 4) | (b[1] as u16 & 0x0F);
                o[1] = ((b[2] as u16) << 4) | (b[1] as u16 >> 4);
            }
        }
        Packing::LsbBits => {
            let bits = layout.bit_depth as u32;
            let mask = (1u32 << bits) - 1;
            // A little-endian bit reservoir: whole bytes enter at the top, samples leave from the
            // bottom; it never holds more than bits + 7 < 32 bits.
            let (mut acc, mut have) = (0u32, 0u32);
            let mut bytes = s.iter();
            for o in out.iter_mut() {
                while have < bits {
                    acc |= (*bytes.next().unwrap_or(&0) as u32) << have;
                    have += 8;
                }
                *o = (acc & mask) as u16;
                acc >>= bits;
                have -= bits;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mesopic_pipeline::Channel;

    #[test]
    fn codes_and_names_agree_with_the_pfnc_table() {
        // Spot checks against PFNC 2.x (the values GVSP carries).
        assert_eq!(by_code(0x0108_0001).unwrap().name, "Mono8");
        assert_eq!(by_code(0x0110_0005).unwrap().name, "Mono12");
        assert_eq!(by_code(0x0110_0007).unwrap().name, "Mono16");
        assert_eq!(by_code(0x0110_007B).unwrap().name, "SCF1WGWR16");
        assert_eq!(by_code(0x0108_0067).unwrap().name, "SCF1WBWG8");
        // Bayer RG8: no panchromatic sites, unknown here.
        assert_eq!(by_code(0x0108_0009), None);
        assert_eq!(by_name("scf1wrwg12p").unwrap().code, 0x010C_0080);
        // PFNC codes carry the bits per pixel in bits 16..23: check every entry against it.
        for l in LAYOUTS {
            let occupied = (l.code >> 16) & 0xFF;
            let expected = match l.packing {
                Packing::U8 => 8,
                Packing::U16Le => 16,
                Packing::LsbBits | Packing::Gev12Packed => l.bit_depth as u32,
            };
            assert_eq!(occupied, expected, "{}", l.name);
            assert_eq!(by_code(l.code), Some(*l), "{} code unique", l.name);
            assert_eq!(by_name(l.name), Some(*l), "{} name unique", l.name);
            // The phase is spelled in the name.
            if let Some(p) = l.scf1_phase {
                assert!(l.name.starts_with(p), "{}", l.name);
            } else {
                assert!(l.name.starts_with("Mono"), "{}", l.name);
            }
        }
    }

    #[test]
    fn scf1_formats_map_to_their_tiles() {
        let mono = CfaTile::parse("SCF1WBWG").unwrap();
        // SCF1WGWR: PGPR / GPRP / PBPG / BPGP (the model notes' default tile).
        let t = by_name("SCF1WGWR12").unwrap().cfa(mono);
        assert_eq!(t.to_string(), "PGPR/GPRP/PBPG/BPGP");
        assert_eq!(t.channel_at(1, 0), Channel::G);
        assert_eq!(t.channel_at(0, 3), Channel::B);
        let t = by_name("SCF1WRWG8").unwrap().cfa(mono);
        assert_eq!(t.channel_at(1, 0), Channel::R);
        assert_eq!(t.channel_at(3, 2), Channel::B);
        let t = by_name("SCF1WGWB16").unwrap().cfa(mono);
        assert_eq!(t.channel_at(3, 0), Channel::B);
        assert_eq!(t.channel_at(1, 2), Channel::R);
        // A mono format takes the camera's tile as given.
        assert_eq!(by_name("Mono16").unwrap().cfa(mono), mono);
        assert_eq!(by_name("Mono12").unwrap().white_level(), 4095);
        assert_eq!(by_name("Mono8").unwrap().white_level(), 255);
    }

    #[test]
    fn the_preferred_format_is_sparse_cfa_then_deepest_mono() {
        assert_eq!(
            choose(&["Mono8", "Mono16", "BayerRG8"]).unwrap().name,
            "Mono16"
        );
        assert_eq!(
            choose(&["Mono16", "SCF1WGWR12", "SCF1WGWR8"]).unwrap().name,
            "SCF1WGWR12"
        );
        assert_eq!(choose(&["Mono12Packed", "Mono12"]).unwrap().name, "Mono12");
        let e = choose(&["BayerRG8", "RGB8"]).unwrap_err();
        assert!(e.contains("BayerRG8") && e.contains("panchromatic"), "{e}");
    }

    #[test]
    fn unpacks_hand_worked_bytes() {
        let mut out = [0u16; 4];
        // Mono8, 2x2, stride 3 (one padding byte per row).
        unpack(
            &by_name("Mono8").unwrap(),
            &[1, 2, 99, 3, 4],
            2,
            2,
            3,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [1, 2, 3, 4]);
        // Mono12 in u16 LE: 0x0ABC, 0x0FFF; a stray high bit is masked.
        let mut out = [0u16; 2];
        unpack(
            &by_name("Mono12").unwrap(),
            &[0xBC, 0x0A, 0xFF, 0xFF],
            2,
            1,
            4,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [0x0ABC, 0x0FFF]);
        // Mono16 keeps all bits.
        unpack(
            &by_name("Mono16").unwrap(),
            &[0x34, 0x12, 0xFF, 0xFF],
            2,
            1,
            4,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [0x1234, 0xFFFF]);
        // Mono12p: samples 0xABC, 0x123 -> bytes BC, 3A, 12 (LSB first).
        unpack(
            &by_name("Mono12p").unwrap(),
            &[0xBC, 0x3A, 0x12],
            2,
            1,
            3,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [0xABC, 0x123]);
        // Mono12Packed: 0xABC, 0x123 -> AB, 3C, 12 (high bytes, then the two low nibbles).
        unpack(
            &by_name("Mono12Packed").unwrap(),
            &[0xAB, 0x3C, 0x12],
            2,
            1,
            3,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [0xABC, 0x123]);
        // Mono10p: 4 samples 0x3FF, 0x000, 0x155, 0x2AA in 5 bytes, bit stream LSB first:
        // bits 0..9 = 3FF, 10..19 = 000, 20..29 = 155, 30..39 = 2AA.
        let v: u64 = 0x3FF | (0x155 << 20) | (0x2AA << 30);
        let b = v.to_le_bytes();
        let mut out = [0u16; 4];
        unpack(&by_name("Mono10p").unwrap(), &b[..5], 4, 1, 5, &mut out).unwrap();
        assert_eq!(out, [0x3FF, 0x000, 0x155, 0x2AA]);
    }

    #[test]
    fn packed_formats_round_trip_a_slow_bit_by_bit_packer() {
        // Reference packer: writes each sample's bits one at a time, LSB first.
        fn pack(samples: &[u16], bits: u32) -> Vec<u8> {
            let mut out = vec![0u8; (samples.len() * bits as usize).div_ceil(8)];
            let mut pos = 0usize;
            for &s in samples {
                for b in 0..bits {
                    if (s >> b) & 1 == 1 {
                        out[pos / 8] |= 1 << (pos % 8);
                    }
                    pos += 1;
                }
            }
            out
        }
        for name in ["Mono10p", "Mono12p", "SCF1WGWR12p", "SCF1WBWG10p"] {
            let l = by_name(name).unwrap();
            let (w, h) = (8usize, 3usize);
            let samples: Vec<u16> = (0..w * h)
                .map(|i| ((i as u32).wrapping_mul(2_654_435_761) >> 7) as u16 & l.white_level())
                .collect();
            // Pack row by row, padding each row with 2 bytes.
            let row = l.row_bytes(w);
            let stride = row + 2;
            let mut src = vec![0xEEu8; stride * h];
            for y in 0..h {
                let p = pack(&samples[y * w..(y + 1) * w], l.bit_depth as u32);
                src[y * stride..y * stride + row].copy_from_slice(&p);
            }
            let mut out = vec![0u16; w * h];
            unpack(&l, &src, w, h, stride, &mut out).unwrap();
            assert_eq!(out, samples, "{name}");
        }
    }

    #[test]
    fn bad_geometry_is_an_error_not_a_panic() {
        let l = by_name("Mono16").unwrap();
        let mut out = [0u16; 4];
        let e = unpack(&l, &[0u8; 7], 2, 2, 4, &mut out).unwrap_err();
        assert!(e.contains("needs 8 bytes") && e.contains("holds 7"), "{e}");
        let e = unpack(&l, &[0u8; 8], 2, 2, 3, &mut out).unwrap_err();
        assert!(e.contains("stride 3"), "{e}");
        let e = unpack(&l, &[0u8; 8], 2, 1, 4, &mut out).unwrap_err();
        assert!(e.contains("holds 4 samples"), "{e}");
        let mut out = [0u16; 3];
        let e = unpack(
            &by_name("Mono12Packed").unwrap(),
            &[0u8; 6],
            3,
            1,
            6,
            &mut out,
        )
        .unwrap_err();
        assert!(e.contains("odd"), "{e}");
    }
}
