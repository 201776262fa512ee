//! `mesopic bench`: the whole per-frame path timed on generated frames (cli.md, issue 7).
//!
//! Before any timing, the virtual camera films its `chart` scenario (a ColorChecker, a
//! Siemens star and rows of letters: a textured scene with the simulated sensor's noise) once
//! per exposure of a bracket of `--exposures` exposures. The frames then cycle through one
//! [`Pipeline`] at output = sensor rate: every output frame pushes one new exposure and
//! renders (demosaic of the incoming exposure, HDR merge fused with LMSR, goal histograms,
//! adaptation step, both renderings, tone mapping, kappa, RGB8). After `--warm-up` frames,
//! `--frames` frames are timed, each stage from the pipeline's own `FrameReport::timings` and
//! the whole frame around `Pipeline::process`.
//!
//! Reported: median, p99 and least ms per stage and per frame, frames per second over the
//! timed loop, allocations per frame in steady state (every thread, counted by the binary's
//! global [`CountingAllocator`](mesopic_pipeline::alloc_count::CountingAllocator)), peak
//! resident memory (VmHWM) and the instruction set of each stage. `--compare-scalar` runs the
//! same frames a second time with the scalar reference kernels and reports the speedup per
//! stage.

use std::time::Instant;

use clap::Args;
use mesopic_calibration::Response as CalResponse;
use mesopic_pipeline::alloc_count::allocations;
use mesopic_pipeline::demosaic::Denoise;
use mesopic_pipeline::pipeline::{FrameReport, Pipeline, PipelineSettings, StartState};
use mesopic_pipeline::radiance::MAX_EXPOSURES;
use mesopic_pipeline::render::RenderSettings;
use mesopic_pipeline::{FrameMeta, Isa, MosaicView};
use mesopic_platform::virtual_camera::scenario::{Illuminant, Scenario};
use mesopic_platform::virtual_camera::{
    ExposureMode, VirtualCamera, VirtualCameraConfig, MIN_EXPOSURE_S,
};
use mesopic_platform::{BracketEntry, BracketSchedule, FrameFormat, FrameSource, RawFrameBuf};
use serde_json::{json, Map, Value};

use super::process::positive;
use super::simulate::parse_size;
use crate::error::CmdError;
use crate::setup;

/// Sensor frames per second of the generated stream: output = sensor rate, so this is also
/// the model's clock step (1/30 s, a video rate).
const SENSOR_FPS: f64 = 30.0;

/// Ratio between neighbouring exposures of the generated bracket: two stops, the spacing of
/// a typical HDR video bracket (the merge's hat weights overlap well).
const BRACKET_STEP: f64 = 4.0;

/// Smallest ratio between neighbouring exposures when a long bracket must be squeezed into
/// the frame interval: the window needs distinct exposures, and closer ones add no range.
const MIN_BRACKET_STEP: f64 = 1.05;

/// Most frames one bench may time: the per-frame samples are kept (8 numbers a frame), and
/// more than a million frames is a typo.
const MAX_FRAMES: usize = 1_000_000;

/// Stages timed.
const NS: usize = 7;

/// Stage names, in path order, as they appear in the text table and the JSON `stages`. A
/// fused frame (the default after the first) runs `fused` and `analysis` instead of
/// `merge_lmsr`, `statistics` and `render`; `--two-pass` runs the latter on every frame. The
/// table leaves out the stages no timed frame ran.
const STAGES: [&str; NS] = [
    "demosaic",
    "merge_lmsr",
    "statistics",
    "adaptation",
    "render",
    "fused",
    "analysis",
];

/// The fused pass's parts, as the table's indented rows and the JSON `fused_parts` keys: each
/// the time the pass's threads spent in it per frame, divided by the thread count
/// (`StageTimings::fused_parts_us`).
const PARTS: [&str; 3] = ["merge_rows", "count_rows", "render_rows"];

/// Arguments of `mesopic bench`.
#[derive(Debug, Clone, Args)]
#[command(after_help = "Examples:\n  mesopic bench\n  \
    mesopic bench --size 1920x1080 --threads 1\n  \
    mesopic bench --json --size 320x184 --frames 5\n  \
    mesopic bench --frames 30 --compare-scalar   (the scalar run is slow: ~0.3 s a frame)\n\n\
    Stages: demosaic (of the incoming exposure, with the denoiser, pushed into the window), \
    merge_lmsr (HDR merge of the bracket fused with RGBP -> LMSR and Y), statistics (the goal \
    histograms), adaptation (the viewer's step), render (both renderings, tone mapping, kappa, \
    RGB8); by default every frame after the first runs merge, statistics and render as one \
    row pass, fused (the goal and the tone mapping analysis from the previous frame), then \
    analysis (the goal and the tone mapper's analysis for the next frame). The fused pass's \
    indented parts (merge_rows, count_rows, render_rows; JSON fused_parts) are the time its \
    threads spent in each per frame, divided by the thread count. --two-pass times the stages \
    one by one.")]
pub struct BenchArgs {
    /// Frame size in photosites (multiples of 4).
    #[arg(long, default_value = "1320x736", value_name = "WxH")]
    pub size: String,
    /// Exposures in the bracket (the window merged every frame), 1 to 16.
    #[arg(long, default_value = "3", value_name = "N")]
    pub exposures: usize,
    /// Frames timed (after the warm-up).
    #[arg(long, default_value = "200", value_name = "N")]
    pub frames: usize,
    /// Frames run before timing (fill the window, warm the caches and the thread pools).
    #[arg(long, default_value = "20", value_name = "N")]
    pub warm_up: usize,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Instruction set of the SIMD kernels: auto, scalar (the reference kernels), sse4.1, avx2,
    /// avx512 (AVX-512 F/BW/DQ/VL: the kernels with a 512-bit copy run it, the others their
    /// AVX2 copy; auto picks it where the CPU has it) or neon.
    #[arg(long, default_value = "auto", value_name = "ISA")]
    pub isa: String,
    /// Demosaic denoiser: impulse (the default), median7 (the paper's 7x7 median) or none.
    #[arg(long, default_value = "impulse", value_name = "DENOISE")]
    pub denoise: String,
    /// Also run the frames with the scalar reference kernels and report the speedup per stage.
    #[arg(long)]
    pub compare_scalar: bool,
    /// White luminance of the filmed chart, cd/m^2 (default: a dim, mesopic room).
    #[arg(long, default_value = "10", value_name = "CD")]
    pub scene_luminance: String,
    /// The viewer at the first frame: adapted-to:CD[:R], state:CONES,RODS or goal (default:
    /// adapted to daylight, so the viewer keeps adapting and both renderings run every frame).
    #[arg(long, default_value = "adapted-to:10000", value_name = "START")]
    pub start: String,
    /// One JSON object on stdout (cli.md's contract) instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Run every frame in the two-pass order (merge, statistics, render each over the whole
    /// frame, each frame analysed before it is rendered) instead of the fused row pass.
    #[arg(long)]
    pub two_pass: bool,
}

/// The generated frames: one raw frame per bracket entry, filmed before any timing.
struct Frames {
    format: FrameFormat,
    bufs: Vec<RawFrameBuf>,
    metas: Vec<FrameMeta>,
}

/// What one run measured.
#[derive(Debug, Clone)]
struct RunResult {
    /// Microseconds per timed frame, per stage (in [`STAGES`] order).
    stages: [Vec<f64>; NS],
    /// Microseconds per timed frame in the fused pass's parts (in [`PARTS`] order).
    parts: [Vec<f64>; 3],
    /// Microseconds per timed frame around `Pipeline::process`.
    total: Vec<f64>,
    /// Per frame, the total minus the stages: argument checks and, with a pool, the
    /// hand-over of the render to a pool thread and back.
    unattributed: Vec<f64>,
    /// Wall seconds of the timed loop.
    loop_s: f64,
    /// CPU ns of every thread of the process over the timed loop.
    cpu_ns: Option<u64>,
    /// CPU microseconds of the calling thread per timed frame (empty without procfs).
    main_cpu: Vec<f64>,
    /// Allocations on every thread during the timed loop.
    allocations: u64,
    /// Timed frames whose viewer was not at the goal (the second rendering and kappa ran).
    both_renderings: usize,
    /// Resident memory the pipeline added: VmRSS after the warm-up minus before
    /// `Pipeline::new` (its buffers, the output frame, its pools' thread stacks), MiB.
    pipeline_rss_mib: Option<f64>,
    /// Instruction sets in use: demosaic, merge, render.
    isa: [Isa; 3],
}

/// Median, p99, least and mean of a sample, in ms (means add up: the stages' means sum to
/// the mean of their per-frame sums).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Summary {
    median_ms: f64,
    p99_ms: f64,
    min_ms: f64,
    mean_ms: f64,
}

impl Summary {
    /// The summary of `us` (microseconds; need not be sorted). p99 is the nearest-rank
    /// percentile: the smallest sample at or above 99% of the samples.
    fn of(us: &[f64]) -> Summary {
        let mut s = us.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        if n == 0 {
            return Summary {
                median_ms: f64::NAN,
                p99_ms: f64::NAN,
                min_ms: f64::NAN,
                mean_ms: f64::NAN,
            };
        }
        let median = if n % 2 == 1 {
            s[n / 2]
        } else {
            0.5 * (s[n / 2 - 1] + s[n / 2])
        };
        let rank = ((0.99 * n as f64).ceil() as usize).clamp(1, n);
        Summary {
            median_ms: median * 1e-3,
            p99_ms: s[rank - 1] * 1e-3,
            min_ms: s[0] * 1e-3,
            mean_ms: s.iter().sum::<f64>() / n as f64 * 1e-3,
        }
    }

    fn json(&self) -> Value {
        json!({
            "median_ms": self.median_ms,
            "p99_ms": self.p99_ms,
            "min_ms": self.min_ms,
            "mean_ms": self.mean_ms,
        })
    }
}

/// Peak resident memory of this process, MiB (VmHWM of /proc/self/status; `None` where there
/// is no procfs).
pub fn peak_rss_mib() -> Option<f64> {
    status_mib("VmHWM:")
}

/// A memory line of /proc/self/status (`VmHWM:`, `VmRSS:`), MiB.
fn status_mib(key: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kib: f64 = line
        .trim_start_matches(key)
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib / 1024.0)
}

/// `clock_gettime` clocks (Linux's numbering, the same on x86_64 and aarch64).
#[cfg(target_os = "linux")]
mod cpu_clock {
    /// CPU time of every thread of the process.
    pub const PROCESS: i32 = 2;
    /// CPU time of the calling thread.
    pub const THREAD: i32 = 3;

    #[repr(C)]
    struct Timespec {
        tv_sec: i64,
        tv_nsec: i64,
    }

    extern "C" {
        // The C library's, linked into every Rust binary on Linux.
        fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
    }

    /// The clock's time, ns; exact (the kernel adds the running slice), allocates nothing.
    pub fn ns(clock: i32) -> Option<u64> {
        let mut ts = Timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec for the call's duration.
        let r = unsafe { clock_gettime(clock, &mut ts) };
        (r == 0).then(|| ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64)
    }
}

#[cfg(not(target_os = "linux"))]
mod cpu_clock {
    pub const PROCESS: i32 = 0;
    pub const THREAD: i32 = 0;
    pub fn ns(_clock: i32) -> Option<u64> {
        None
    }
}

/// Whether the binary's global allocator counts (a probe allocation moves the counter).
fn allocator_counts() -> bool {
    let before = allocations();
    let probe = std::hint::black_box(Box::new(std::hint::black_box(7u64)));
    drop(probe);
    allocations() > before
}

/// The exposures of an `n`-entry bracket, shortest first: the longest is `short` (the
/// oracle's shortest, which keeps the chart's white below saturation) times
/// [`BRACKET_STEP`]^(n-1), capped at `max_s`, and the others step down from it by
/// [`BRACKET_STEP`] (less when `n` steps would go below `min_s`), so a dim scene whose
/// shortest useful exposure is already near the frame interval still gets a real bracket
/// (shorter exposures that only the highlights need).
fn bracket_exposures(n: usize, short: f64, max_s: f64, min_s: f64) -> Result<Vec<f64>, CmdError> {
    let long = (short * BRACKET_STEP.powi(n as i32 - 1)).min(max_s);
    if n == 1 {
        return Ok(vec![long]);
    }
    let step = BRACKET_STEP.min((long / min_s).powf(1.0 / (n - 1) as f64));
    if step < MIN_BRACKET_STEP {
        return Err(CmdError::Usage(format!(
            "--exposures {n}: no room for {n} distinct exposures between the sensor's \
             {min_s:.2e} s and {long:.2e} s"
        )));
    }
    Ok((0..n)
        .map(|k| long / step.powi((n - 1 - k) as i32))
        .collect())
}

/// Films the chart once per bracket entry.
fn film(w: usize, h: usize, n: usize, white_cd_m2: f64) -> Result<Frames, CmdError> {
    let usage = CmdError::Usage;
    let scenario = Scenario::Chart {
        luminance_cd_m2: white_cd_m2,
        illuminant: Illuminant::D65,
    };
    let config = VirtualCameraConfig {
        width: w,
        height: h,
        fps: SENSOR_FPS,
        time_scale: 1.0,
        exposure: ExposureMode::Auto,
        ..VirtualCameraConfig::new(scenario)
    };
    config
        .validate()
        .map_err(|e| usage(format!("--size {w}x{h}: {e}")))?;
    let max_s = config.max_exposure_s();
    let mut cam = VirtualCamera::new(config).map_err(|e| usage(format!("bench scene: {e}")))?;
    let short = cam.auto_bracket(0.0).entries()[0].exposure_s;
    let entries: Vec<BracketEntry> = bracket_exposures(n, short, max_s, MIN_EXPOSURE_S)?
        .into_iter()
        .map(|exposure_s| BracketEntry {
            exposure_s,
            gain: 1.0,
        })
        .collect();
    let schedule =
        BracketSchedule::new(&entries).map_err(|e| usage(format!("--exposures {n}: {e}")))?;
    cam.set_bracket(&schedule)
        .map_err(|e| CmdError::Runtime(format!("bench scene: {e}")))?;
    let format = cam.format();
    let mut bufs = Vec::with_capacity(n);
    let mut metas = Vec::with_capacity(n);
    for _ in 0..n {
        let mut buf = RawFrameBuf::new(format);
        let info = cam
            .next_frame(&mut buf)
            .map_err(|e| CmdError::Runtime(format!("bench scene: {e}")))?;
        bufs.push(buf);
        metas.push(info.meta);
    }
    Ok(Frames {
        format,
        bufs,
        metas,
    })
}

/// The settings of one run.
#[derive(Debug, Clone, Copy)]
struct RunSpec {
    threads: usize,
    isa: Isa,
    denoise: Denoise,
    start: StartState,
    warm_up: usize,
    frames: usize,
    two_pass: bool,
}

/// Builds a pipeline for `frames` and times `spec.frames` frames after the warm-up.
fn run_once(
    frames: &Frames,
    cal: &mesopic_calibration::Calibration,
    spec: &RunSpec,
) -> Result<RunResult, CmdError> {
    let f = &frames.format;
    let (w, h, n) = (f.width, f.height, frames.bufs.len());
    let mut settings = PipelineSettings {
        threads: spec.threads,
        exposures: n,
        start: spec.start,
        render: RenderSettings {
            pupil: setup::pupil(cal),
            ..RenderSettings::default()
        },
        measure_stages: true,
        isa: Some(spec.isa),
        fused: !spec.two_pass,
        ..PipelineSettings::default()
    };
    settings.demosaic.denoise = spec.denoise;
    let rss0 = status_mib("VmRSS:");
    let mut p = Pipeline::new(
        w,
        h,
        f.cfa,
        setup::sensor_params(cal)?,
        setup::display_params(cal),
        settings,
    )
    .map_err(|e| CmdError::Usage(format!("pipeline: {e}")))?;
    let views: Vec<MosaicView<'_>> = frames
        .bufs
        .iter()
        .map(|b| b.view())
        .collect::<Result<_, _>>()
        .map_err(|e| CmdError::Runtime(format!("bench frame: {e}")))?;
    // The whole loop runs on one of the pipeline's pool threads (`Pipeline::install`): the
    // frames then enter the pool without injecting a job from outside, which is what
    // allocates with several threads (pipeline/src/pipeline.rs), as a live loop would run.
    p.install(|p| -> Result<RunResult, CmdError> {
        let mut out = vec![0u8; 3 * w * h];
        let mut stages: [Vec<f64>; NS] = std::array::from_fn(|_| Vec::with_capacity(spec.frames));
        let mut parts: [Vec<f64>; 3] = std::array::from_fn(|_| Vec::with_capacity(spec.frames));
        let mut total = Vec::with_capacity(spec.frames);
        let mut main_cpu = Vec::with_capacity(spec.frames);
        let mut unattributed = Vec::with_capacity(spec.frames);
        // Frames are `1 / SENSOR_FPS` apart on the sensor's clock.
        let interval_ns = (1e9 / SENSOR_FPS).round() as u64;
        let mut step = |i: usize| -> Result<(FrameReport, f64, Option<f64>), CmdError> {
            let k = i % n;
            let meta = FrameMeta {
                sequence: i as u64,
                timestamp_ns: i as u64 * interval_ns,
                ..frames.metas[k]
            };
            let c = cpu_clock::ns(cpu_clock::THREAD);
            let t = Instant::now();
            let rep = p
                .process(&views[k], &meta, &mut out)
                .map_err(|e| CmdError::Runtime(format!("frame {i}: {e}")))?;
            let wall = t.elapsed().as_secs_f64() * 1e6;
            let c = c
                .zip(cpu_clock::ns(cpu_clock::THREAD))
                .map(|(a, b)| b.saturating_sub(a) as f64 * 1e-3);
            Ok((rep, wall, c))
        };
        for i in 0..spec.warm_up {
            step(i)?;
        }
        let pipeline_rss_mib = rss0.zip(status_mib("VmRSS:")).map(|(a, b)| b - a);
        let mut both = 0;
        let cpu0 = cpu_clock::ns(cpu_clock::PROCESS);
        let allocs = allocations();
        let started = Instant::now();
        for i in spec.warm_up..spec.warm_up + spec.frames {
            let (rep, us, c) = step(i)?;
            if let Some(c) = c {
                main_cpu.push(c);
            }
            let t = rep.timings;
            for (s, v) in stages.iter_mut().zip([
                t.demosaic_us,
                t.merge_us,
                t.stats_us,
                t.adapt_us,
                t.render_us,
                t.fused_us,
                t.analysis_us,
            ]) {
                s.push(v);
            }
            let fp = t.fused_parts_us;
            for (s, v) in parts
                .iter_mut()
                .zip([fp.merge_us, fp.count_us, fp.render_us])
            {
                s.push(v);
            }
            total.push(us);
            unattributed.push(
                us - (t.demosaic_us
                    + t.merge_us
                    + t.stats_us
                    + t.adapt_us
                    + t.render_us
                    + t.fused_us
                    + t.analysis_us),
            );
            if rep.state != rep.goal {
                both += 1;
            }
        }
        let loop_s = started.elapsed().as_secs_f64();
        let allocations = allocations() - allocs;
        let cpu_ns = cpu0
            .zip(cpu_clock::ns(cpu_clock::PROCESS))
            .map(|(a, b)| b.saturating_sub(a));
        Ok(RunResult {
            stages,
            parts,
            total,
            unattributed,
            loop_s,
            cpu_ns,
            main_cpu,
            allocations,
            both_renderings: both,
            pipeline_rss_mib,
            // The demosaic has no AVX-512 copy: it runs its AVX2 one.
            isa: [spec.isa.without_avx512(), spec.isa, spec.isa],
        })
    })
}

/// Summaries of one run: per stage, and the total.
fn summaries(r: &RunResult) -> ([Summary; NS], Summary) {
    (
        std::array::from_fn(|i| Summary::of(&r.stages[i])),
        Summary::of(&r.total),
    )
}

/// The stage -> summary JSON object of a run.
fn stages_json(s: &[Summary; NS]) -> Value {
    let mut m = Map::new();
    for (name, v) in STAGES.iter().zip(s) {
        m.insert(name.to_string(), v.json());
    }
    Value::Object(m)
}

/// The fused parts' JSON object (`null` when no timed frame ran the fused pass).
fn fused_parts_json(r: &RunResult) -> Value {
    if r.parts.iter().flatten().all(|&v| v == 0.0) {
        return Value::Null;
    }
    let mut m = Map::new();
    for (name, v) in PARTS.iter().zip(&r.parts) {
        m.insert(name.to_string(), Summary::of(v).json());
    }
    Value::Object(m)
}

pub fn run(args: &BenchArgs) -> Result<(), CmdError> {
    let usage = CmdError::Usage;
    let (w, h) = parse_size(&args.size)?;
    if !(1..=MAX_EXPOSURES).contains(&args.exposures) {
        return Err(usage(format!(
            "--exposures {}: expected 1 to {MAX_EXPOSURES}",
            args.exposures
        )));
    }
    if !(1..=MAX_FRAMES).contains(&args.frames) {
        return Err(usage(format!(
            "--frames {}: expected 1 to {MAX_FRAMES}",
            args.frames
        )));
    }
    if args.warm_up > MAX_FRAMES {
        return Err(usage(format!(
            "--warm-up {}: expected at most {MAX_FRAMES}",
            args.warm_up
        )));
    }
    let threads = setup::threads(args.threads)?;
    let isa = Isa::parse(args.isa.trim()).map_err(|e| usage(format!("--isa: {e}")))?;
    let denoise: Denoise = args
        .denoise
        .trim()
        .parse()
        .map_err(|e| usage(format!("--denoise: {e}")))?;
    let white = positive("--scene-luminance", &args.scene_luminance)?;
    let start = setup::parse_start(&args.start)?;
    if !allocator_counts() {
        return Err(CmdError::Runtime(
            "this binary's global allocator does not count allocations (it needs \
             mesopic_pipeline::alloc_count::CountingAllocator as #[global_allocator])"
                .into(),
        ));
    }

    let frames = film(w, h, args.exposures, white)?;
    let mut cal = setup::load_calibration(None, setup::FrameOrigin::SimulatedSensor)?;
    let s = &mut cal.sensor;
    if (s.black_level, s.white_level) != (frames.format.black_level, frames.format.white_level) {
        // As in `Engine::new`: a linear response takes the frames' own levels.
        match s.response {
            CalResponse::Linear => {
                s.black_level = frames.format.black_level;
                s.white_level = frames.format.white_level;
            }
            CalResponse::Lut(_) => {
                return Err(CmdError::Runtime(
                    "the simulated sensor's calibration does not match its frames' levels".into(),
                ))
            }
        }
    }
    let spec = RunSpec {
        threads,
        isa,
        denoise,
        start,
        warm_up: args.warm_up,
        frames: args.frames,
        two_pass: args.two_pass,
    };
    let main = run_once(&frames, &cal, &spec)?;
    let scalar = if args.compare_scalar {
        Some(run_once(
            &frames,
            &cal,
            &RunSpec {
                isa: Isa::Scalar,
                ..spec
            },
        )?)
    } else {
        None
    };
    let peak = peak_rss_mib();

    let (st, tot) = summaries(&main);
    let fps = args.frames as f64 / main.loop_s.max(1e-12);
    let per_frame = main.allocations as f64 / args.frames as f64;
    let speedups = scalar.as_ref().map(|sc| {
        let (sst, stot) = summaries(sc);
        // NaN (JSON null) for a stage neither run timed.
        let ratio = |a: &Summary, b: &Summary| a.median_ms / b.median_ms;
        let per: [f64; NS] = std::array::from_fn(|i| ratio(&sst[i], &st[i]));
        (sst, stot, per, ratio(&stot, &tot))
    });
    let isa_names = main.isa.map(Isa::name);
    let cpu_per_frame = main.cpu_ns.map(|ns| ns as f64 * 1e-6 / args.frames as f64);
    let main_cpu = Summary::of(&main.main_cpu);
    let un = Summary::of(&main.unattributed);

    if args.json {
        let mut obj = json!({
            "width": w,
            "height": h,
            "exposures": args.exposures,
            "threads": threads,
            "isa": isa.name(),
            "stage_isa": {
                "demosaic": isa_names[0],
                "merge_lmsr": isa_names[1],
                "render": isa_names[2],
            },
            "denoise": args.denoise.trim(),
            "frames": args.frames,
            "warm_up": args.warm_up,
            "stages": stages_json(&st),
            "fused_parts": fused_parts_json(&main),
            "total": tot.json(),
            "unattributed": un.json(),
            "fps": fps,
            "fps_of_median": 1e3 / tot.median_ms,
            "allocations_per_frame": per_frame,
            "peak_rss_mib": peak,
            "pipeline_rss_mib": main.pipeline_rss_mib,
            "both_renderings_frames": main.both_renderings,
            "cpu_ms_per_frame": cpu_per_frame,
            "main_thread_cpu": (!main.main_cpu.is_empty()).then(|| main_cpu.json()),
        });
        if let (Some((sst, stot, per, total)), Some(o)) = (&speedups, obj.as_object_mut()) {
            o.insert(
                "scalar".into(),
                json!({"stages": stages_json(sst), "total": stot.json()}),
            );
            let mut m = Map::new();
            for (name, v) in STAGES.iter().zip(per) {
                m.insert(name.to_string(), json!(v));
            }
            m.insert("total".into(), json!(total));
            o.insert("speedup_vs_scalar".into(), Value::Object(m));
        }
        println!("{obj}");
        return Ok(());
    }

    println!(
        "mesopic bench: {w}x{h}, {} exposures, {threads} thread(s), denoise {}, {} frames \
         timed after {} warm-up",
        args.exposures,
        args.denoise.trim(),
        args.frames,
        args.warm_up
    );
    println!(
        "instruction set: {} (demosaic {}, merge {}, render {})",
        isa.name(),
        isa_names[0],
        isa_names[1],
        isa_names[2]
    );
    let header = if speedups.is_some() {
        format!(
            "{:<12} {:>10} {:>10} {:>10} {:>12} {:>8}",
            "stage", "median ms", "p99 ms", "least ms", "scalar ms", "speedup"
        )
    } else {
        format!(
            "{:<12} {:>10} {:>10} {:>10}",
            "stage", "median ms", "p99 ms", "least ms"
        )
    };
    println!("{header}");
    let row = |name: &str, s: &Summary, sc: Option<(&Summary, f64)>| {
        let base = format!(
            "{name:<12} {:>10.3} {:>10.3} {:>10.3}",
            s.median_ms, s.p99_ms, s.min_ms
        );
        match sc {
            Some((c, r)) => println!("{base} {:>12.3} {:>7.1}x", c.median_ms, r),
            None => println!("{base}"),
        }
    };
    for (i, name) in STAGES.iter().enumerate() {
        if main.stages[i].iter().all(|&v| v == 0.0) {
            continue;
        }
        row(
            name,
            &st[i],
            speedups.as_ref().map(|(sst, _, per, _)| (&sst[i], per[i])),
        );
        if *name == "fused" {
            for (part, v) in PARTS.iter().zip(&main.parts) {
                row(&format!(" {part}"), &Summary::of(v), None);
            }
        }
    }
    row("(other)", &un, None);
    row(
        "total",
        &tot,
        speedups.as_ref().map(|(_, stot, _, t)| (stot, *t)),
    );
    println!(
        "{fps:.1} frames per second over the timed loop ({:.1} from the median frame)",
        1e3 / tot.median_ms
    );
    if let Some(c) = cpu_per_frame {
        println!(
            "CPU per frame: {c:.3} ms, every thread; calling thread median {:.3} ms, least \
             {:.3} ms (load-independent figures on a shared machine)",
            main_cpu.median_ms, main_cpu.min_ms
        );
    }
    println!(
        "allocations per frame in steady state: {per_frame} ({} in {} frames, every thread)",
        main.allocations, args.frames
    );
    match peak {
        Some(m) => println!("peak resident memory: {m:.1} MiB (VmHWM, whole process)"),
        None => println!("peak resident memory: unknown (no /proc/self/status)"),
    }
    if let Some(m) = main.pipeline_rss_mib {
        println!(
            "resident memory of the pipeline (its buffers and pools, after warm-up): {m:.1} MiB"
        );
    }
    println!(
        "both renderings (viewer not at the goal) on {} of {} timed frames",
        main.both_renderings, args.frames
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_is_the_median_and_nearest_rank_p99() {
        // 1..=100 us: median (50 + 51) / 2, p99 the 99th value, least 1.
        let v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let s = Summary::of(&v);
        assert_eq!(s.median_ms, 50.5e-3);
        assert_eq!(s.p99_ms, 99e-3);
        assert_eq!(s.min_ms, 1e-3);
        // Odd count: the middle value; with fewer than 100 samples p99 is the largest.
        let s = Summary::of(&[3.0, 1000.0, 2.0]);
        assert_eq!(s.median_ms, 3e-3);
        assert_eq!(s.p99_ms, 1.0);
        assert!(Summary::of(&[]).median_ms.is_nan());
    }

    #[test]
    fn brackets_are_two_stops_apart_and_fit_the_frame_interval() {
        let ratios = |e: &[f64]| e.windows(2).map(|p| p[1] / p[0]).collect::<Vec<_>>();
        // Room for all: 1, 4, 16 ms.
        let e = bracket_exposures(3, 1e-3, 0.03, 1e-5).unwrap();
        assert!(
            (e[0] - 1e-3).abs() < 1e-12 && (e[2] - 16e-3).abs() < 1e-12,
            "{e:?}"
        );
        assert!(ratios(&e).iter().all(|r| (r - 4.0).abs() < 1e-9));
        // A dim scene (shortest useful 26 ms of at most 30): the longest is capped at 30 ms
        // and the others still two stops apart below it.
        let e = bracket_exposures(3, 0.026, 0.03, 1e-5).unwrap();
        assert!((e[2] - 0.03).abs() < 1e-12, "{e:?}");
        assert!(ratios(&e).iter().all(|r| (r - 4.0).abs() < 1e-9), "{e:?}");
        // 16 exposures between 10 us and 30 ms: squeezed to (3000)^(1/15) apart.
        let e = bracket_exposures(16, 0.026, 0.03, 1e-5).unwrap();
        assert!(
            (e[0] - 1e-5).abs() < 1e-12 && (e[15] - 0.03).abs() < 1e-12,
            "{e:?}"
        );
        assert!(ratios(&e).iter().all(|&r| r > 1.5 && r < 4.0));
        assert_eq!(
            bracket_exposures(1, 0.026, 0.03, 1e-5).unwrap(),
            vec![0.026]
        );
        // No room at all: a usage error, not a bracket of equal exposures.
        assert_eq!(
            bracket_exposures(3, 1e-5, 1e-5, 1e-5)
                .unwrap_err()
                .exit_code(),
            2
        );
    }

    #[test]
    fn peak_rss_is_read_from_procfs() {
        if std::path::Path::new("/proc/self/status").exists() {
            let m = peak_rss_mib().unwrap();
            // A test process holds at least its own binary's pages, and less than 64 GiB.
            assert!(m > 0.5 && m < 65536.0, "{m}");
        }
    }
}
