//! The whole demosaic, one pixel at a time, written for clarity rather than speed: the
//! reference the fast [`Demosaicer`](super::Demosaicer) is tested against for every
//! instruction set, and the executable definition of the method.

use super::impulse::impulse_pixel;
use super::interp::normconv_pixel;
use super::layout::Layout;
use super::median::median7_reference;
use super::ratio::ratio_pixel;
use super::{DemosaicConfig, Denoise, Method};
use crate::cfa::{CfaTile, Channel};
use crate::error::PipelineError;
use crate::frame::MosaicView;
use crate::planes::{Plane, Rgbp};

/// Demosaics `mosaic` per pixel (allocating freely); `config.isa` and `threads` are ignored.
pub fn demosaic(
    mosaic: &MosaicView,
    cfa: CfaTile,
    config: &DemosaicConfig,
) -> Result<Rgbp<u16>, PipelineError> {
    let layout = Layout::new(cfa)?;
    let (w, h) = (mosaic.width(), mosaic.height());
    let filter = config.denoise == Denoise::Impulse;
    let mut raw = Plane::new(w, h);
    for y in 0..h {
        for x in 0..w {
            raw.row_mut(y)[x] = impulse_pixel(mosaic, &layout, filter, x, y);
        }
    }
    let mut planes: Rgbp<u16> = Rgbp::new(w, h);
    for c in Channel::ALL {
        let tent = layout.tents[c.index()];
        for y in 0..h {
            for x in 0..w {
                let v = if c == Channel::P && cfa.channel_at(x, y) == Channel::P {
                    raw.row(y)[x]
                } else {
                    normconv_pixel(&raw, &cfa, c, tent, x, y)
                };
                planes.plane_mut(c).row_mut(y)[x] = v;
            }
        }
    }
    if config.denoise == Denoise::Median7 {
        let mut med = Rgbp::new(w, h);
        for c in Channel::ALL {
            median7_reference(planes.plane(c), med.plane_mut(c));
        }
        planes = med;
    }
    if config.method == Method::Paper {
        let max = mosaic.white_level() - mosaic.black_level();
        let p = planes.plane(Channel::P).clone();
        for c in Channel::COLOURS {
            let tent = layout.tents[c.index()];
            for y in 0..h {
                for x in 0..w {
                    let pcl = normconv_pixel(&p, &cfa, c, tent, x, y);
                    let cl = planes.plane(c).row(y)[x];
                    planes.plane_mut(c).row_mut(y)[x] =
                        ratio_pixel(p.row(y)[x], pcl, cl, config.ratio_floor, max);
                }
            }
        }
    }
    Ok(planes)
}
