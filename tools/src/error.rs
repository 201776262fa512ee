//! The error every command returns: usage (bad input, exit code 2) or runtime (exit 1), with
//! the one line that goes to stderr.

/// A command failure: `Usage` is bad input (exit 2), `Runtime` a failure while running, e.g.
/// a file that cannot be written (exit 1). `Display` is the one line for stderr.
#[derive(Debug, Clone, PartialEq)]
pub enum CmdError {
    Usage(String),
    Runtime(String),
}

impl CmdError {
    /// The process exit code of cli.md: 2 for bad input, 1 for runtime failures.
    pub fn exit_code(&self) -> u8 {
        match self {
            CmdError::Usage(_) => 2,
            CmdError::Runtime(_) => 1,
        }
    }
}

impl std::fmt::Display for CmdError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CmdError::Usage(m) | CmdError::Runtime(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for CmdError {}

/// Generic platform code (e.g. a [`mesopic_platform::FrameSink`]) reads a kind: a command's
/// error is neither a timeout nor a lost device, so it is `Other`.
impl mesopic_platform::Error for CmdError {
    fn kind(&self) -> mesopic_platform::ErrorKind {
        mesopic_platform::ErrorKind::Other
    }
}
