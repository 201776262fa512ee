//! Clean shutdown on SIGINT and SIGTERM: a `sigaction` handler that only stores to an atomic
//! flag (async-signal-safe), polled by the capture loop between frames. The handler is
//! installed with `SA_RESETHAND`, so a second Ctrl-C kills the process the usual way if the
//! shutdown itself hangs (e.g. a blocked pipe).

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

/// Set by the handler: atomics are the only state a signal handler may touch safely.
static STOP: AtomicBool = AtomicBool::new(false);
/// The signal number that arrived (0: none), for the summary's "stopped by".
static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    SIGNAL.store(sig, Ordering::SeqCst);
    STOP.store(true, Ordering::SeqCst);
}

/// Installs the handler for SIGINT and SIGTERM. Returns an error message if the OS refuses.
pub fn install() -> Result<(), String> {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction is a valid "no flags, empty mask" value; the handler only
        // performs atomic stores, which are async-signal-safe.
        let rc = unsafe {
            let mut act: libc::sigaction = std::mem::zeroed();
            act.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            act.sa_flags = libc::SA_RESETHAND | libc::SA_RESTART;
            libc::sigemptyset(&mut act.sa_mask);
            libc::sigaction(sig, &act, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(format!(
                "cannot install the handler of signal {sig}: {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    // A file-size limit (`ulimit -f`) must come back from write() as EFBIG, which the clip
    // writer turns into a clean "disk full" stop with a valid file, not kill the process.
    // SAFETY: setting a signal's disposition to SIG_IGN has no handler to be unsafe about.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    Ok(())
}

/// True once SIGINT or SIGTERM arrived.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// The name of the signal that arrived, if any.
pub fn received() -> Option<&'static str> {
    match SIGNAL.load(Ordering::SeqCst) {
        0 => None,
        libc::SIGINT => Some("SIGINT"),
        libc::SIGTERM => Some("SIGTERM"),
        _ => Some("a signal"),
    }
}

/// Held by the unit tests that raise a signal or run the live loop: the flags are global to
/// the test process, so a test that raises one clears them before it lets the others run.
#[cfg(test)]
pub static TEST_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// [`TEST_LOCK`], whether or not a test holding it panicked.
#[cfg(test)]
pub fn test_lock() -> std::sync::MutexGuard<'static, ()> {
    TEST_LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigterm_sets_the_flag_instead_of_killing() {
        let _serial = test_lock();
        install().unwrap();
        assert!(!stop_requested());
        // SAFETY: raising a signal whose handler was just installed.
        assert_eq!(unsafe { libc::raise(libc::SIGTERM) }, 0);
        assert!(stop_requested());
        assert_eq!(received(), Some("SIGTERM"));
        // Back to no signal for the other tests of this process.
        STOP.store(false, Ordering::SeqCst);
        SIGNAL.store(0, Ordering::SeqCst);
    }
}
