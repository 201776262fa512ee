//! Property tests of the demosaic stage: for any mosaic, levels, tile phase, method and
//! denoiser, the output is in range, every instruction set equals the per-pixel reference,
//! and a flat field stays flat.

use mesopic_pipeline::demosaic::{reference, DemosaicConfig, Demosaicer, Denoise, Method};
use mesopic_pipeline::{CfaTile, Channel, Isa, MosaicView, Rgbp};
use proptest::prelude::*;

const TILES: [&str; 5] = ["SCF1WGWR", "SCF1WBWG", "SCF1WGWB", "SCF1WRWG", "RGBP"];

fn config() -> impl Strategy<Value = (Method, Denoise)> {
    (
        prop_oneof![Just(Method::Paper), Just(Method::Bilinear)],
        prop_oneof![
            Just(Denoise::Impulse),
            Just(Denoise::Median7),
            Just(Denoise::None)
        ],
    )
}

/// A mosaic of 1 to 6 tiles each way with samples anywhere in u16 (above white too: they
/// count as saturated), and black < white.
fn mosaic() -> impl Strategy<Value = (usize, usize, Vec<u16>, u16, u16, usize)> {
    (
        1usize..=6,
        1usize..=6,
        0..TILES.len(),
        1u16..=65535,
        any::<u16>(),
    )
        .prop_flat_map(|(tw, th, tile, white, black)| {
            let (w, h) = (tw * 4, th * 4);
            let black = black % white;
            (
                Just(w),
                Just(h),
                prop::collection::vec(any::<u16>(), w * h),
                Just(black),
                Just(white),
                Just(tile),
            )
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn any_mosaic_gives_in_range_output_equal_to_the_reference(
        (w, h, data, black, white, tile) in mosaic(),
        (method, denoise) in config(),
    ) {
        let tile = CfaTile::parse(TILES[tile]).unwrap();
        let m = MosaicView::new(&data, w, h, w, 16, black, white).unwrap();
        let cfg = DemosaicConfig { method, denoise, ..Default::default() };
        let want = reference::demosaic(&m, tile, &cfg).unwrap();
        for isa in Isa::all_supported() {
            let mut d = Demosaicer::new(w, h, tile, DemosaicConfig { isa, ..cfg }).unwrap();
            let mut out = Rgbp::new(w, h);
            d.process(&m, &mut out).unwrap();
            for c in Channel::ALL {
                let got = out.plane(c).data();
                prop_assert!(got.iter().all(|&v| v <= white - black), "{isa} {c:?} out of range");
                prop_assert_eq!(got, want.plane(c).data(), "{} {:?}", isa, c);
            }
        }
    }

    #[test]
    fn any_flat_field_stays_flat(
        level in 0u16..=4095, tile in 0..TILES.len(), (method, denoise) in config(),
    ) {
        let tile = CfaTile::parse(TILES[tile]).unwrap();
        let (w, h) = (24, 16);
        let data = vec![level; w * h];
        let m = MosaicView::new(&data, w, h, w, 12, 0, 4095).unwrap();
        let mut d = Demosaicer::new(w, h, tile, DemosaicConfig { method, denoise, ..Default::default() }).unwrap();
        let mut out = Rgbp::new(w, h);
        d.process(&m, &mut out).unwrap();
        for c in Channel::ALL {
            prop_assert!(out.plane(c).data().iter().all(|&v| v == level));
        }
    }
}
