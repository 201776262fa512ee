//! Four-channel images out: `.exr` float32 with channels R, G, B, A holding the four planes in
//! the order named (R, G, B, P or L, M, S, R), or `.tiff` 16-bit with four samples per pixel.

use crate::error::CmdError;
use mesopic_pipeline::{Plane, Rgbp};
use std::path::Path;

/// The container a path's extension asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FourFormat {
    Exr,
    Tiff,
}

impl FourFormat {
    /// From the extension (`.exr`, `.tif`, `.tiff`); anything else is a usage error.
    pub fn of(path: &Path) -> Result<FourFormat, CmdError> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("exr") => Ok(FourFormat::Exr),
            Some("tif" | "tiff") => Ok(FourFormat::Tiff),
            _ => Err(CmdError::Usage(format!(
                "{}: the output must end in .exr (float32) or .tiff (16-bit)",
                path.display()
            ))),
        }
    }
}

/// Interleaves four planes (in plane order) into pixels.
fn interleave<T: Copy>(planes: [&Plane<T>; 4]) -> Vec<T> {
    let n = planes[0].data().len();
    let mut out = Vec::with_capacity(4 * n);
    for i in 0..n {
        for p in planes {
            out.push(p.data()[i]);
        }
    }
    out
}

/// Writes u16 planes: as 16-bit TIFF samples, or as their DN values in float32 EXR.
pub fn write_u16(path: &Path, planes: &Rgbp<u16>) -> Result<(), CmdError> {
    let (w, h) = (planes.width() as u32, planes.height() as u32);
    let p = &planes.planes;
    let result = match FourFormat::of(path)? {
        FourFormat::Tiff => image::ImageBuffer::<image::Rgba<u16>, _>::from_raw(
            w,
            h,
            interleave([&p[0], &p[1], &p[2], &p[3]]),
        )
        .expect("sizes match")
        .save_with_format(path, image::ImageFormat::Tiff),
        FourFormat::Exr => {
            let f: Vec<f32> = interleave([&p[0], &p[1], &p[2], &p[3]])
                .into_iter()
                .map(f32::from)
                .collect();
            image::Rgba32FImage::from_raw(w, h, f)
                .expect("sizes match")
                .save_with_format(path, image::ImageFormat::OpenExr)
        }
    };
    result.map_err(|e| CmdError::Runtime(format!("{}: cannot write: {e}", path.display())))
}

/// Writes f32 planes: float32 EXR, or TIFF 16-bit after scaling by `tiff_scale` (clamped).
// The radiance dumps of `mesopic still` (--dump-rgbp, --dump-lmsr) are its callers.
#[allow(dead_code)]
pub fn write_f32(path: &Path, planes: &Rgbp<f32>, tiff_scale: f32) -> Result<(), CmdError> {
    let (w, h) = (planes.width() as u32, planes.height() as u32);
    let p = &planes.planes;
    let px = interleave([&p[0], &p[1], &p[2], &p[3]]);
    let result = match FourFormat::of(path)? {
        FourFormat::Exr => image::Rgba32FImage::from_raw(w, h, px)
            .expect("sizes match")
            .save_with_format(path, image::ImageFormat::OpenExr),
        FourFormat::Tiff => {
            let q: Vec<u16> = px
                .iter()
                .map(|&v| (v * tiff_scale).round().clamp(0.0, 65535.0) as u16)
                .collect();
            image::ImageBuffer::<image::Rgba<u16>, _>::from_raw(w, h, q)
                .expect("sizes match")
                .save_with_format(path, image::ImageFormat::Tiff)
        }
    };
    result.map_err(|e| CmdError::Runtime(format!("{}: cannot write: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exr_keeps_f32_values_and_the_channel_order() {
        let dir = crate::scratch::scratch_dir("four");
        let mut planes: Rgbp<f32> = Rgbp::new(3, 2);
        for (c, p) in planes.planes.iter_mut().enumerate() {
            for (i, v) in p.data_mut().iter_mut().enumerate() {
                *v = (c as f32 + 1.0) * 1e-3 * (i as f32 + 0.5);
            }
        }
        let path = dir.join("four.exr");
        write_f32(&path, &planes, 1.0).unwrap();
        let back = image::open(&path).unwrap().into_rgba32f();
        for (i, px) in back.pixels().enumerate() {
            for c in 0..4 {
                assert_eq!(px.0[c], planes.planes[c].data()[i], "pixel {i} channel {c}");
            }
        }
        assert!(FourFormat::of(Path::new("x.png")).is_err());
    }
}
