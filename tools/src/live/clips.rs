//! The recordings of `mesopic run`: [`ClipSwitch`] starts and stops MCAP clips while the loop
//! runs. `--record PATH.mcap` records from the first frame into PATH; the record button
//! ([`super::buttons`]) stops the clip being written (finished cleanly: summary and footer)
//! and starts a new numbered one on the next press, `DIR/STEM-NNN.mcap`, where NNN is the
//! next number no file in DIR has yet (never an overwrite).
//!
//! A clip that fails to write (disk full, file-size limit) stops the recording, never the
//! display: the writer has already cut the clip back to its last complete chunk. The first
//! such error is kept for the run's exit code (1). Writing a frame allocates nothing; starting
//! and stopping a clip do (once per press).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mesopic_platform::recording::Telemetry;
use mesopic_platform::{FrameFormat, FrameInfo, RawFrameBuf};

use crate::error::CmdError;
use crate::sinks::McapRecorder;

/// Digits of a clip's number: 999 clips a directory before the names grow a digit (they
/// still sort, and numbering goes on).
const NUMBER_DIGITS: usize = 3;

/// What every clip of the run holds.
#[derive(Debug, Clone)]
pub struct ClipSpec {
    /// The raw frames' format.
    pub format: FrameFormat,
    /// The processed channel's size, if recorded.
    pub processed: Option<(usize, usize)>,
    /// Whether the telemetry channel is recorded.
    pub telemetry: bool,
    /// The clip's `mesopic.clip` metadata.
    pub metadata: BTreeMap<String, String>,
}

struct Current {
    path: PathBuf,
    rec: McapRecorder,
    frames: u64,
}

/// The clip being recorded, if any, and the ones finished.
pub struct ClipSwitch {
    spec: ClipSpec,
    dir: PathBuf,
    stem: String,
    next: u64,
    /// The file the source reads (never recorded over).
    source_file: Option<PathBuf>,
    current: Option<Current>,
    finished: Vec<(PathBuf, u64)>,
    failure: Option<CmdError>,
}

impl ClipSwitch {
    /// Numbered clips go to `dir/stem-NNN.mcap` (see [`ClipSwitch::create_dir`]).
    pub fn new(spec: ClipSpec, dir: &Path, stem: &str, source_file: Option<&Path>) -> ClipSwitch {
        ClipSwitch {
            spec,
            dir: dir.to_path_buf(),
            stem: stem.to_string(),
            next: 1,
            source_file: source_file.map(Path::to_path_buf),
            current: None,
            finished: Vec::new(),
            failure: None,
        }
    }

    /// Creates the directory of the numbered clips if it is missing (when a record button
    /// can start them: a bad directory is then an error at start-up, not at the first press).
    pub fn create_dir(&self) -> Result<(), CmdError> {
        std::fs::create_dir_all(&self.dir).map_err(|e| {
            CmdError::Usage(format!(
                "{}: cannot create the recording directory: {e}",
                self.dir.display()
            ))
        })
    }

    /// Numbered clips beside `path`, named after it (`night.mcap`: `night-001.mcap`, ...).
    pub fn beside(spec: ClipSpec, path: &Path, source_file: Option<&Path>) -> ClipSwitch {
        let dir = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let stem = path
            .file_stem()
            .map_or("clip".into(), |s| s.to_string_lossy().into_owned());
        ClipSwitch::new(spec, &dir, &stem, source_file)
    }

    /// Starts recording into `path` (`--record PATH.mcap`, from the first frame).
    pub fn start_at(&mut self, path: &Path) -> Result<(), CmdError> {
        self.stop()?;
        crate::cmd::run::refuse_overwrite(self.source_file.as_deref(), path)?;
        let rec = McapRecorder::create(
            path,
            self.spec.format,
            self.spec.processed,
            self.spec.telemetry,
            self.spec.metadata.clone(),
        )?;
        self.current = Some(Current {
            path: path.to_path_buf(),
            rec,
            frames: 0,
        });
        Ok(())
    }

    /// The next numbered clip's path: the first `STEM-NNN.mcap` from the last number used on
    /// that does not exist.
    pub fn next_path(&mut self) -> PathBuf {
        loop {
            let p = self.dir.join(format!(
                "{}-{:0width$}.mcap",
                self.stem,
                self.next,
                width = NUMBER_DIGITS
            ));
            if !p.exists() {
                return p;
            }
            self.next += 1;
        }
    }

    /// Starts a new numbered clip (the record button); returns its path.
    pub fn start_next(&mut self) -> Result<PathBuf, CmdError> {
        let p = self.next_path();
        self.next += 1;
        self.start_at(&p)?;
        Ok(p)
    }

    /// Finishes the clip being recorded, if any: its path and raw frame count.
    pub fn stop(&mut self) -> Result<Option<(PathBuf, u64)>, CmdError> {
        let Some(mut c) = self.current.take() else {
            return Ok(None);
        };
        let frames = c.rec.finish()?;
        self.finished.push((c.path.clone(), frames));
        Ok(Some((c.path, frames)))
    }

    /// The clip being recorded and the frames in it so far.
    pub fn recording(&self) -> Option<(&Path, u64)> {
        self.current.as_ref().map(|c| (c.path.as_path(), c.frames))
    }

    /// Clips finished so far (path, raw frames).
    pub fn finished(&self) -> &[(PathBuf, u64)] {
        &self.finished
    }

    /// The first recording error, if any (the recording stopped on it).
    pub fn failure(&self) -> Option<&CmdError> {
        self.failure.as_ref()
    }

    /// Keeps `e` as the run's recording error if it is the first.
    pub fn fail(&mut self, e: CmdError) {
        self.failure.get_or_insert(e);
    }

    /// Records one processed frame into the current clip, if any: the raw frame, the
    /// rendered `rgb` (if the clip has the channel) and the telemetry `t`. A write error
    /// stops the recording (the clip keeps what was written up to its last complete chunk)
    /// and is kept for [`ClipSwitch::failure`]; the run goes on.
    pub fn write(&mut self, buf: &RawFrameBuf, info: &FrameInfo, rgb: &[u8], t: &Telemetry) {
        let Some(c) = self.current.as_mut() else {
            return;
        };
        let written = c
            .rec
            .raw(buf, info)
            .and_then(|()| c.rec.processed(rgb, info.meta.timestamp_ns))
            .and_then(|()| c.rec.telemetry(t));
        match written {
            Ok(()) => c.frames += 1,
            Err(e) => {
                eprintln!(
                    "mesopic: recording {} stopped: {e}; the display goes on",
                    c.path.display()
                );
                let mut c = self.current.take().expect("checked above");
                // The writer has cut the clip back to its last complete chunk; finishing may
                // fail the same way, and the first error is the one to report.
                let _ = c.rec.finish();
                self.failure.get_or_insert(e);
            }
        }
    }

    /// Whether a clip is being recorded.
    pub fn is_recording(&self) -> bool {
        self.current.is_some()
    }
}
