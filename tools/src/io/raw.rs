//! Raw stills: a single-channel 16-bit (or 8-bit) PNG, a 16-bit TIFF, or a binary PGM (P5,
//! maxval up to 65535, big endian), holding the mosaic as read from the sensor.

use crate::error::CmdError;
use std::path::Path;

/// A raw mosaic read from a file.
#[derive(Debug, Clone)]
pub struct RawStill {
    pub width: usize,
    pub height: usize,
    /// Bits per sample the file implies: 16 for 16-bit PNG/TIFF, 8 for 8-bit, the bits of the
    /// maxval for PGM.
    pub bit_depth: u8,
    /// The file's own white level where it states one (PGM maxval), else `2^bit_depth - 1`.
    pub white_level: u16,
    pub data: Vec<u16>,
}

/// Reads a raw still, detecting the format from its first bytes.
pub fn read_raw(path: &Path) -> Result<RawStill, CmdError> {
    let name = path.display();
    let bytes = std::fs::read(path)
        .map_err(|e| CmdError::Usage(format!("{name}: cannot read the raw still: {e}")))?;
    read_raw_bytes(&name.to_string(), &bytes)
}

/// Parses a raw still held in memory (PNG, TIFF or P5 PGM, detected from the first bytes);
/// `name` names it in errors. The entry point of the fuzz target `raw_still`.
pub fn read_raw_bytes(name: &str, bytes: &[u8]) -> Result<RawStill, CmdError> {
    if bytes.is_empty() {
        return Err(CmdError::Usage(format!("{name}: the file is empty")));
    }
    let still = if bytes.starts_with(b"P5") {
        read_pgm(name, bytes)?
    } else if bytes.starts_with(b"P2") || bytes.starts_with(b"P6") || bytes.starts_with(b"P3") {
        return Err(CmdError::Usage(format!(
            "{name}: only binary greyscale PGM (P5) is a raw still; this is a {} file",
            String::from_utf8_lossy(&bytes[..2])
        )));
    } else {
        read_with_image(name, bytes)?
    };
    if still.width == 0 || still.height == 0 {
        return Err(CmdError::Usage(format!(
            "{name}: the image is empty ({}x{})",
            still.width, still.height
        )));
    }
    Ok(still)
}

fn read_with_image(name: &str, bytes: &[u8]) -> Result<RawStill, CmdError> {
    let format = image::guess_format(bytes).map_err(|_| {
        CmdError::Usage(format!(
            "{name}: not a raw still (expected a 16-bit PNG, a 16-bit TIFF or a P5 PGM)"
        ))
    })?;
    if !matches!(format, image::ImageFormat::Png | image::ImageFormat::Tiff) {
        return Err(CmdError::Usage(format!(
            "{name}: {format:?} is not a raw still format (expected a 16-bit PNG, a 16-bit TIFF \
             or a P5 PGM)"
        )));
    }
    let img = image::load_from_memory_with_format(bytes, format).map_err(|e| {
        CmdError::Usage(format!("{name}: truncated or corrupt {format:?} file: {e}"))
    })?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let (bit_depth, data) = match img {
        image::DynamicImage::ImageLuma16(b) => (16, b.into_raw()),
        image::DynamicImage::ImageLuma8(b) => {
            (8, b.into_raw().into_iter().map(u16::from).collect())
        }
        other => {
            let channels = other.color().channel_count();
            return Err(CmdError::Usage(format!(
                "{name}: a raw still must have one channel (the sensor mosaic), this {format:?} \
                 has {channels} ({:?})",
                other.color()
            )));
        }
    };
    let white_level = ((1u32 << bit_depth) - 1) as u16;
    Ok(RawStill {
        width,
        height,
        bit_depth,
        white_level,
        data,
    })
}

/// Parses a binary PGM: `P5`, whitespace, width, height, maxval (comments allowed), one
/// whitespace byte, then the samples (1 byte each for maxval < 256, else 2 bytes big endian).
fn read_pgm(name: &str, bytes: &[u8]) -> Result<RawStill, CmdError> {
    let bad = |what: &str| CmdError::Usage(format!("{name}: PGM header: {what}"));
    let mut pos = 2;
    let mut fields = [0usize; 3];
    for (i, field) in fields.iter_mut().enumerate() {
        // Skip whitespace and comments.
        loop {
            match bytes.get(pos) {
                Some(b) if b.is_ascii_whitespace() => pos += 1,
                Some(b'#') => {
                    while bytes.get(pos).is_some_and(|&b| b != b'\n') {
                        pos += 1;
                    }
                }
                _ => break,
            }
        }
        let start = pos;
        while bytes.get(pos).is_some_and(|b| b.is_ascii_digit()) {
            pos += 1;
        }
        let label = ["width", "height", "maxval"][i];
        let text = std::str::from_utf8(&bytes[start..pos]).unwrap_or("");
        *field = text
            .parse()
            .map_err(|_| bad(&format!("expected the {label} as a decimal number")))?;
    }
    let [width, height, maxval] = fields;
    if !(1..=65535).contains(&maxval) {
        return Err(bad(&format!("maxval {maxval}; expected 1 to 65535")));
    }
    if !bytes.get(pos).is_some_and(|b| b.is_ascii_whitespace()) {
        return Err(bad("expected one whitespace byte after the maxval"));
    }
    pos += 1;
    let bpp = if maxval < 256 { 1 } else { 2 };
    let need = width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(bpp))
        .ok_or_else(|| bad("width x height overflows"))?;
    let body = &bytes[pos..];
    if body.len() < need {
        return Err(CmdError::Usage(format!(
            "{name}: truncated PGM: {width}x{height} needs {need} bytes of samples, the file has {}",
            body.len()
        )));
    }
    let data: Vec<u16> = if bpp == 1 {
        body[..need].iter().map(|&b| b as u16).collect()
    } else {
        body[..need]
            .chunks_exact(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect()
    };
    if let Some(i) = data.iter().position(|&v| v as usize > maxval) {
        return Err(CmdError::Usage(format!(
            "{name}: PGM sample {} at ({}, {}) is above the maxval {maxval}",
            data[i],
            i % width,
            i / width
        )));
    }
    let bit_depth = (u16::BITS - (maxval as u16).leading_zeros()) as u8;
    Ok(RawStill {
        width,
        height,
        bit_depth,
        white_level: maxval as u16,
        data,
    })
}

/// Splits `FILE@SECONDS` (a raw still and its exposure time).
pub fn parse_raw_spec(spec: &str) -> Result<(&str, f64), CmdError> {
    let (file, secs) = spec.rsplit_once('@').ok_or_else(|| {
        CmdError::Usage(format!(
            "--raw {spec}: expected FILE@SECONDS, e.g. shot_a.png@0.004"
        ))
    })?;
    let s: f64 = secs.parse().map_err(|_| {
        CmdError::Usage(format!("--raw {spec}: {secs:?} is not a number of seconds"))
    })?;
    if !(s.is_finite() && s > 0.0) {
        return Err(CmdError::Usage(format!(
            "--raw {spec}: the exposure must be a positive number of seconds, not {secs}"
        )));
    }
    Ok((file, s))
}

/// One exposure of a bracket: the still, its exposure time, and the file name for messages.
#[derive(Debug, Clone)]
pub struct BracketFrame {
    pub still: RawStill,
    pub exposure_s: f64,
    pub name: String,
}

/// Reads `FILE@SECONDS` specs into a bracket: at least one frame, every frame the same size,
/// no exposure time given twice.
pub fn read_bracket(specs: &[String]) -> Result<Vec<BracketFrame>, CmdError> {
    let mut frames: Vec<BracketFrame> = Vec::with_capacity(specs.len());
    for spec in specs {
        let (file, exposure_s) = parse_raw_spec(spec)?;
        let still = read_raw(Path::new(file))?;
        if let Some(first) = frames.first() {
            if (still.width, still.height) != (first.still.width, first.still.height) {
                return Err(CmdError::Usage(format!(
                    "{file}: {}x{}, but {} is {}x{}; a bracket must share its size",
                    still.width, still.height, first.name, first.still.width, first.still.height
                )));
            }
        }
        if let Some(dup) = frames.iter().find(|f| f.exposure_s == exposure_s) {
            return Err(CmdError::Usage(format!(
                "--raw {spec}: exposure {exposure_s} s is given twice (also {}); each frame of a \
                 bracket needs its own exposure",
                dup.name
            )));
        }
        frames.push(BracketFrame {
            still,
            exposure_s,
            name: file.to_string(),
        });
    }
    if frames.is_empty() {
        return Err(CmdError::Usage(
            "--raw: at least one FILE@SECONDS is needed".into(),
        ));
    }
    Ok(frames)
}

/// Writes a mosaic as a P5 PGM (16-bit big endian when `maxval > 255`).
#[cfg(test)]
pub fn write_pgm(
    path: &Path,
    width: usize,
    height: usize,
    maxval: u16,
    data: &[u16],
) -> std::io::Result<()> {
    let mut out = format!("P5\n{width} {height}\n{maxval}\n").into_bytes();
    for &v in &data[..width * height] {
        if maxval > 255 {
            out.extend_from_slice(&v.to_be_bytes());
        } else {
            out.push(v as u8);
        }
    }
    std::fs::write(path, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file holding `bytes` in a scratch folder (removed when the guard drops).
    fn tmp(name: &str, bytes: &[u8]) -> (crate::scratch::Scratch, std::path::PathBuf) {
        let dir = crate::scratch::scratch_dir("raw");
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        (dir, p)
    }

    #[test]
    fn pgm_round_trip_with_comments_and_both_sample_sizes() {
        let dir = crate::scratch::scratch_dir("pgm");
        let data: Vec<u16> = (0..12).map(|i| i * 300).collect();
        let p = dir.join("a.pgm");
        write_pgm(&p, 4, 3, 4095, &data).unwrap();
        let r = read_raw(&p).unwrap();
        assert_eq!(
            (r.width, r.height, r.bit_depth, r.white_level),
            (4, 3, 12, 4095)
        );
        assert_eq!(r.data, data);
        let (_dir, p) = tmp("c.pgm", b"P5\n# a comment\n2 1\n255\n\x07\xff");
        let r = read_raw(&p).unwrap();
        assert_eq!((r.data, r.bit_depth), (vec![7, 255], 8));
    }

    #[test]
    fn bad_files_name_the_file_and_the_problem() {
        let cases: [(&str, &[u8], &str); 5] = [
            ("t.pgm", b"P5\n4 4\n4095\n\x00\x01", "truncated PGM"),
            ("e.pgm", b"", "empty"),
            ("h.pgm", b"P5\nfour 4\n255\n", "width"),
            ("z.pgm", b"P5\n0 0\n255\n", "empty (0x0)"),
            ("x.png", b"\x89PNG\r\n\x1a\n\x00\x00", "corrupt"),
        ];
        for (name, bytes, want) in cases {
            let e = read_raw(&tmp(name, bytes).1).unwrap_err().to_string();
            assert!(e.contains(name) && e.contains(want), "{name}: {e}");
        }
        let e = read_raw(Path::new("/nonexistent/raw.png"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/nonexistent/raw.png") && e.contains("cannot read"),
            "{e}"
        );
    }

    #[test]
    fn three_channel_png_is_rejected() {
        let dir = crate::scratch::scratch_dir("rgb");
        let p = dir.join("rgb.png");
        image::RgbImage::new(4, 4).save(&p).unwrap();
        let e = read_raw(&p).unwrap_err().to_string();
        assert!(e.contains("one channel") && e.contains("has 3"), "{e}");
    }

    #[test]
    fn raw_specs_need_a_positive_exposure() {
        assert_eq!(parse_raw_spec("a.png@0.004").unwrap(), ("a.png", 0.004));
        assert_eq!(
            parse_raw_spec("dir@x/a.png@2").unwrap(),
            ("dir@x/a.png", 2.0)
        );
        for bad in ["a.png", "a.png@0", "a.png@-1", "a.png@nan", "a.png@fast"] {
            assert_eq!(parse_raw_spec(bad).unwrap_err().exit_code(), 2, "{bad}");
        }
    }
}
