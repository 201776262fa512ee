//! The `mesopic` command-line program.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod error;
// Scratch folders of the unit tests, shared with the CLI tests.
mod io;
mod live;
#[cfg(test)]
#[path = "../../tests/src/scratch.rs"]
mod scratch;
mod setup;
mod sinks;

/// Counts every allocation, so `mesopic bench` can report allocations per frame (the count
/// is two relaxed atomic adds per allocation: nothing measurable elsewhere).
#[global_allocator]
static ALLOCATOR: mesopic_pipeline::alloc_count::CountingAllocator =
    mesopic_pipeline::alloc_count::CountingAllocator;

mod cmd {
    pub mod adaptation;
    pub mod bench;
    pub mod calibrate;
    pub mod demosaic;
    pub mod inspect;
    pub mod plot;
    pub mod process;
    pub mod record;
    pub mod run;
    pub mod simulate;
    pub mod still;
}

/// mesopic: what a viewer would see in the dark.
#[derive(Debug, Parser)]
#[command(
    name = "mesopic",
    version,
    about = "mesopic: renders what a viewer would really see in the dark, from a four-channel \
             RGBP camera, as their eyes adapt (cones, rods, the Purkinje shift)",
    after_help = "Start with `mesopic run` (the built-in virtual camera, frames into \
                  ./mesopic-out/). Exit codes: 0 success, 2 bad input or usage, 1 runtime failure."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Demosaic one raw RGBP still into four planes R, G, B, P (.exr or .tiff).
    Demosaic(cmd::demosaic::DemosaicArgs),
    /// Time course of adaptation after a uniform field steps from --from to --to.
    Adaptation(cmd::adaptation::AdaptationArgs),
    /// Charts of the paper's figures.
    #[command(subcommand)]
    Plot(cmd::plot::PlotCommand),
    /// Calibration fits: spectral (A, M), response (Debevec & Malik), scale.
    Calibrate(cmd::calibrate::CalibrateArgs),
    /// Render a bracket of raw stills as a viewer in a given adaptation state would see it.
    Still(cmd::still::StillArgs),
    /// Film a scenario with the virtual RGBP camera into an MCAP clip.
    Simulate(cmd::simulate::SimulateArgs),
    /// What a clip holds: frames, size, duration, exposures, drops, channels.
    Inspect(cmd::inspect::InspectArgs),
    /// Run a clip through the pipeline into PNG frames, a Y4M stream or an MCAP clip.
    Process(cmd::process::ProcessArgs),
    /// The live loop: a source (virtual camera, clip) through the pipeline to a display sink.
    Run(cmd::run::RunArgs),
    /// Raw frames from a source into an MCAP clip (plus telemetry), no processing.
    Record(cmd::record::RecordArgs),
    /// Time the whole per-frame path on generated frames: per stage, allocations, memory.
    Bench(cmd::bench::BenchArgs),
}

/// glibc's threshold above which `malloc` maps blocks of their own (returned to the kernel on
/// `free`). Why fixed at its initial 128 KiB: by default glibc raises it to the size of every
/// mapped block that is freed (up to 32 MiB), so after `run` rebuilds its pipeline for a new
/// bracket, the new pipeline's frame-sized planes come from the heap instead, the freed ones
/// stay resident in it, and the peak RSS grew by most of a pipeline (docs/perf.md, Memory).
/// Setting it explicitly turns that adjustment off.
const MMAP_THRESHOLD: i32 = 128 * 1024;

/// Fixes glibc's mmap threshold (see [`MMAP_THRESHOLD`]); elsewhere nothing to do.
fn fix_malloc_threshold() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets an allocator parameter; it is called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
    }
}

fn main() -> ExitCode {
    fix_malloc_threshold();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Demosaic(a) => cmd::demosaic::run(a),
        Command::Adaptation(a) => cmd::adaptation::run(a),
        Command::Plot(p) => cmd::plot::run(p),
        Command::Calibrate(c) => cmd::calibrate::run(c),
        Command::Still(s) => cmd::still::run(s),
        Command::Simulate(a) => cmd::simulate::run(a),
        Command::Inspect(a) => cmd::inspect::run(a),
        Command::Process(a) => cmd::process::run(a),
        Command::Run(a) => cmd::run::run(a),
        Command::Record(a) => cmd::record::run(a),
        Command::Bench(a) => cmd::bench::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("mesopic: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
