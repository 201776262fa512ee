//! `mesopic demosaic`: one raw still to four full-resolution planes R, G, B, P (sensor DN with
//! the black level subtracted), as `.exr` float32 or `.tiff` 16-bit.

use crate::error::CmdError;
use crate::io::{four, raw};
use clap::Args;
use mesopic_pipeline::demosaic::{DemosaicConfig, Demosaicer, Denoise, Method};
use mesopic_pipeline::{CfaTile, Isa, MosaicView, Rgbp};
use std::path::PathBuf;

/// Arguments of `mesopic demosaic`.
#[derive(Debug, Clone, Args)]
#[command(
    after_help = "Examples:\n  mesopic demosaic shot.png --out shot.exr\n  \
    mesopic demosaic shot.pgm --out shot.tiff --cfa SCF1WBWG --denoise median7"
)]
pub struct DemosaicArgs {
    /// The raw still: a single-channel 16-bit PNG, 16-bit TIFF, or P5 PGM holding the mosaic
    /// as read from the sensor.
    #[arg(value_name = "RAW")]
    pub raw: PathBuf,
    /// Output file: .exr (float32, channels R,G,B,A = R,G,B,P) or .tiff (16-bit, 4 samples).
    #[arg(long, value_name = "OUT")]
    pub out: PathBuf,
    /// Colour filter tile: a GenICam PFNC phase (SCF1WBWG, SCF1WGWB, SCF1WRWG, SCF1WGWR), 16
    /// letters of R/G/B/P for a 4x4 tile, or 4 letters for a 2x2 tile, row-major from the
    /// first pixel read out. The panchromatic sites are the bright checkerboard of a flat field.
    #[arg(long, default_value = "SCF1WGWR", value_name = "TILE")]
    pub cfa: String,
    /// paper: the paper's method (colour restored from P, no fringes); bilinear: Kumar et al.
    /// 2009 (bilinear colour, the baseline).
    #[arg(long, default_value = "paper", value_name = "METHOD")]
    pub method: String,
    /// impulse (default): clamp each raw sample to its nearest same-colour neighbours'
    /// range, which removes hot pixels and salt-and-pepper noise and keeps fine detail;
    /// median7: the paper's 7x7 median of each plane (costs 1-3 px detail); none.
    #[arg(long, default_value = "impulse", value_name = "DENOISE")]
    pub denoise: String,
    /// Bits per sample of the sensor (default: what the file implies: 16 for 16-bit PNG/TIFF,
    /// the maxval's bits for PGM).
    #[arg(long, value_name = "BITS")]
    pub bit_depth: Option<u8>,
    /// Black level in DN, subtracted from every sample.
    #[arg(long, default_value_t = 0, value_name = "DN")]
    pub black_level: u16,
    /// White (saturation) level in DN (default: 2^bits - 1, or the PGM maxval). A sample above
    /// it is an error: the file or the stated bit depth is wrong.
    #[arg(long, value_name = "DN")]
    pub white_level: Option<u16>,
    /// Instruction set of the kernels: auto, scalar (the per-pixel reference), sse4.1, avx2,
    /// avx512 (the demosaic has no 512-bit copy: it runs the AVX2 one), neon.
    #[arg(long, default_value = "auto", value_name = "ISA")]
    pub isa: String,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
}

pub fn run(args: &DemosaicArgs) -> Result<(), CmdError> {
    let usage = CmdError::Usage;
    let tile = CfaTile::parse(&args.cfa).map_err(|e| usage(format!("--cfa: {e}")))?;
    let method: Method = args
        .method
        .parse()
        .map_err(|e| usage(format!("--method: {e}")))?;
    let denoise: Denoise = args
        .denoise
        .parse()
        .map_err(|e| usage(format!("--denoise: {e}")))?;
    let isa = Isa::parse(&args.isa).map_err(|e| usage(format!("--isa: {e}")))?;
    four::FourFormat::of(&args.out)?;
    if let Some(b) = args.bit_depth.filter(|b| !(1..=16).contains(b)) {
        return Err(usage(format!(
            "--bit-depth {b}: expected 1 to 16 bits per sample"
        )));
    }
    if args.threads == Some(0) {
        return Err(usage("--threads 0: expected at least 1".into()));
    }
    let still = raw::read_raw(&args.raw)?;
    let name = args.raw.display();
    let bit_depth = args.bit_depth.unwrap_or(still.bit_depth);
    let white = args.white_level.unwrap_or(if args.bit_depth.is_some() {
        ((1u32 << bit_depth.min(16)) - 1) as u16
    } else {
        still.white_level
    });
    let (w, h) = (still.width, still.height);
    let mosaic = MosaicView::new(&still.data, w, h, w, bit_depth, args.black_level, white)
        .map_err(|e| usage(format!("{name}: {e}")))?;
    mosaic
        .check_samples()
        .map_err(|e| usage(format!("{name}: {e}")))?;
    let threads = args.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let config = DemosaicConfig {
        method,
        denoise,
        isa,
        threads,
        ..Default::default()
    };
    let mut demosaicer =
        Demosaicer::new(w, h, tile, config).map_err(|e| usage(format!("{name}: {e}")))?;
    let mut planes = Rgbp::new(w, h);
    demosaicer
        .process(&mosaic, &mut planes)
        .map_err(|e| usage(format!("{name}: {e}")))?;
    four::write_u16(&args.out, &planes)?;
    eprintln!(
        "mesopic: demosaiced {name} ({w}x{h}, {tile}, {method:?}, {denoise:?}, {isa}) -> {}",
        args.out.display()
    );
    Ok(())
}
