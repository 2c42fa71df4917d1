//! SIGINT, SIGTERM and SIGHUP: a cleanup runs, then the process exits with status 130.
//!
//! The handler only writes a byte to a pipe (all a signal handler may safely do); a watcher
//! thread reads it and runs the cleanup, which may take locks. By hand over `libc` rather
//! than through a crate: `ctrlc` and its `nix` add ~26 kB to the aarch64 drone binary, whose
//! room under its 20 MB cap is a few tens of kB.
#![allow(unsafe_code)]

use std::sync::atomic::{AtomicI32, Ordering::Relaxed};

/// The pipe's write end (-1 until installed).
static PIPE: AtomicI32 = AtomicI32::new(-1);

extern "C" fn on_signal(_: libc::c_int) {
    let fd = PIPE.load(Relaxed);
    if fd >= 0 {
        let byte = 1u8;
        // SAFETY: write(2) is async-signal-safe; the buffer is one live byte.
        unsafe { libc::write(fd, (&byte as *const u8).cast(), 1) };
    }
}

/// Installs the handler: on a termination signal, `cleanup` runs on the watcher thread and
/// the process exits with 130. Without a pipe or a thread, the default behaviour stays.
pub fn on_termination(cleanup: fn()) {
    let mut fds = [0 as libc::c_int; 2];
    // SAFETY: pipe(2) writes two descriptors into the two-element array.
    if unsafe { libc::pipe(fds.as_mut_ptr()) } != 0 {
        return;
    }
    let read_end = fds[0];
    let watcher = std::thread::Builder::new().name("signals".into()).spawn(move || loop {
        let mut byte = 0u8;
        // SAFETY: read(2) into one live byte from the pipe this thread owns.
        let n = unsafe { libc::read(read_end, (&mut byte as *mut u8).cast(), 1) };
        if n == 1 {
            cleanup();
            std::process::exit(130);
        }
        if n == 0 || std::io::Error::last_os_error().kind() != std::io::ErrorKind::Interrupted {
            return;
        }
    });
    if watcher.is_err() {
        return;
    }
    PIPE.store(fds[1], Relaxed);
    for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
        // SAFETY: `on_signal` is an `extern "C" fn(c_int)` that only calls write(2).
        unsafe { libc::signal(sig, on_signal as *const () as libc::sighandler_t) };
    }
}
