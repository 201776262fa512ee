//! Raw frames: a borrowed view of a sensor mosaic, checked once at construction, and the
//! metadata that travels with it.

use crate::error::PipelineError;

/// A borrowed raw mosaic: one u16 sample per photosite, rows `stride` samples apart.
///
/// Construction checks every invariant the kernels rely on, so that no later stage can index out
/// of bounds: a short buffer, a stride below the width or a black level at or above the white
/// level is an error value.
#[derive(Debug, Clone, Copy)]
pub struct MosaicView<'a> {
    data: &'a [u16],
    width: usize,
    height: usize,
    stride: usize,
    bit_depth: u8,
    black_level: u16,
    white_level: u16,
}

impl<'a> MosaicView<'a> {
    /// Checks and wraps a mosaic. `bit_depth` is 1..=16; `black_level < white_level <=
    /// 2^bit_depth - 1`. Samples are not scanned here (see [`MosaicView::check_samples`]).
    pub fn new(
        data: &'a [u16],
        width: usize,
        height: usize,
        stride: usize,
        bit_depth: u8,
        black_level: u16,
        white_level: u16,
    ) -> Result<Self, PipelineError> {
        if width == 0 || height == 0 {
            return Err(PipelineError::geometry(
                "size",
                format!("{width}x{height}: the mosaic must have at least one row and column"),
            ));
        }
        if stride < width {
            return Err(PipelineError::geometry(
                "stride",
                format!("{stride} samples is less than the width {width}"),
            ));
        }
        let needed = stride
            .checked_mul(height - 1)
            .and_then(|n| n.checked_add(width))
            .ok_or_else(|| PipelineError::geometry("size", "width x height overflows"))?;
        if data.len() < needed {
            return Err(PipelineError::geometry(
                "buffer",
                format!(
                    "{} samples, but {width}x{height} with stride {stride} needs {needed}",
                    data.len()
                ),
            ));
        }
        if !(1..=16).contains(&bit_depth) {
            return Err(PipelineError::value(
                "bit_depth",
                format!("{bit_depth}; expected 1 to 16"),
            ));
        }
        let max = ((1u32 << bit_depth) - 1) as u16;
        if white_level > max {
            return Err(PipelineError::value(
                "white_level",
                format!("{white_level} exceeds the {bit_depth}-bit maximum {max}"),
            ));
        }
        if black_level >= white_level {
            return Err(PipelineError::value(
                "black_level",
                format!("{black_level} must be below the white level {white_level}"),
            ));
        }
        Ok(MosaicView {
            data,
            width,
            height,
            stride,
            bit_depth,
            black_level,
            white_level,
        })
    }

    /// A tightly packed mosaic (stride = width) with the full range of `bit_depth` bits and no
    /// black level: the common case of test scenes and image files.
    pub fn packed(
        data: &'a [u16],
        width: usize,
        height: usize,
        bit_depth: u8,
    ) -> Result<Self, PipelineError> {
        let white = if (1..=16).contains(&bit_depth) {
            ((1u32 << bit_depth) - 1) as u16
        } else {
            0
        };
        Self::new(data, width, height, width, bit_depth, 0, white)
    }

    /// Fails on the first sample above the white level, naming its position: such a sample
    /// means the file or the stated bit depth is wrong, and would otherwise become garbage.
    pub fn check_samples(&self) -> Result<(), PipelineError> {
        for y in 0..self.height {
            if let Some(x) = self.row(y).iter().position(|&v| v > self.white_level) {
                return Err(PipelineError::value(
                    "sample",
                    format!(
                        "value {} at ({x}, {y}) is above the white level {}",
                        self.row(y)[x],
                        self.white_level
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Row `y` (exactly `width` samples). Panics if `y >= height`, like slice indexing.
    #[inline]
    pub fn row(&self, y: usize) -> &'a [u16] {
        &self.data[y * self.stride..y * self.stride + self.width]
    }
    /// Width in photosites.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in photosites.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Distance between rows, in samples.
    pub fn stride(&self) -> usize {
        self.stride
    }
    /// Bits per sample as delivered by the sensor.
    pub fn bit_depth(&self) -> u8 {
        self.bit_depth
    }
    /// The sensor's black level (DN of no light).
    pub fn black_level(&self) -> u16 {
        self.black_level
    }
    /// The sensor's white (saturation) level in DN.
    pub fn white_level(&self) -> u16 {
        self.white_level
    }
}

/// What the camera says about one frame. Times come from the sensor, never from a wall clock
/// inside the pipeline, so replay is deterministic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMeta {
    /// The camera's frame counter; gaps mean dropped frames.
    pub sequence: u64,
    /// Sensor timestamp of the start of exposure, in nanoseconds (any fixed origin).
    pub timestamp_ns: u64,
    /// Exposure time in seconds.
    pub exposure_s: f64,
    /// Analogue gain as a linear factor (1.0 = unity).
    pub analogue_gain: f64,
}

impl FrameMeta {
    /// Checks the fields a radiance computation divides by.
    pub fn validate(&self) -> Result<(), PipelineError> {
        if !(self.exposure_s.is_finite() && self.exposure_s > 0.0) {
            return Err(PipelineError::value(
                "exposure_s",
                format!("{}; expected a positive number of seconds", self.exposure_s),
            ));
        }
        if !(self.analogue_gain.is_finite() && self.analogue_gain > 0.0) {
            return Err(PipelineError::value(
                "analogue_gain",
                format!("{}; expected a positive factor", self.analogue_gain),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_buffer_wrong_stride_and_bad_levels_are_errors() {
        let data = vec![0u16; 16];
        assert!(MosaicView::packed(&data, 4, 4, 12).is_ok());
        let e = MosaicView::packed(&data, 4, 5, 12).unwrap_err();
        assert!(e.to_string().contains("needs 20"), "{e}");
        let e = MosaicView::new(&data, 4, 4, 3, 12, 0, 4095).unwrap_err();
        assert!(e.to_string().starts_with("stride"), "{e}");
        assert!(MosaicView::new(&data, 4, 4, 4, 12, 0, 4096).is_err());
        assert!(MosaicView::new(&data, 4, 4, 4, 12, 100, 100).is_err());
        assert!(MosaicView::new(&data, 0, 4, 4, 12, 0, 4095).is_err());
        assert!(MosaicView::new(&data, 4, 4, 4, 17, 0, 4095).is_err());
    }

    #[test]
    fn padded_stride_reads_the_right_rows() {
        let data: Vec<u16> = (0..12).collect();
        let v = MosaicView::new(&data, 2, 2, 5, 16, 0, 65535).unwrap();
        assert_eq!(v.row(0), &[0, 1]);
        assert_eq!(v.row(1), &[5, 6]);
    }

    #[test]
    fn samples_above_white_are_found_with_their_position() {
        let mut data = vec![100u16; 16];
        data[9] = 4000;
        let v = MosaicView::new(&data, 4, 4, 4, 12, 0, 3000).unwrap();
        let e = v.check_samples().unwrap_err().to_string();
        assert!(e.contains("(1, 2)") && e.contains("4000"), "{e}");
    }

    #[test]
    fn metadata_rejects_zero_and_nan_exposure() {
        let m = FrameMeta {
            sequence: 0,
            timestamp_ns: 0,
            exposure_s: 0.01,
            analogue_gain: 1.0,
        };
        assert!(m.validate().is_ok());
        assert!(FrameMeta {
            exposure_s: 0.0,
            ..m
        }
        .validate()
        .is_err());
        assert!(FrameMeta {
            exposure_s: f64::NAN,
            ..m
        }
        .validate()
        .is_err());
        assert!(FrameMeta {
            analogue_gain: -1.0,
            ..m
        }
        .validate()
        .is_err());
    }
}
