//! A one-line progress display on stderr for commands over many frames, drawn only when
//! stderr is a terminal: `[=========>          ] 12/30 name  0:12 < 0:18`.

use std::cell::{Cell, RefCell};
use std::io::{IsTerminal, Write};
use std::time::Instant;

/// Bar width in characters.
const WIDTH: usize = 24;

/// The progress of `len` units; draws nothing when stderr is not a terminal.
pub struct Progress {
    len: u64,
    pos: Cell<u64>,
    msg: RefCell<String>,
    start: Instant,
    shown: bool,
}

/// `m:ss`.
fn clock(secs: u64) -> String {
    format!("{}:{:02}", secs / 60, secs % 60)
}

impl Progress {
    /// A progress line over `len` units, at 0.
    pub fn new(len: u64) -> Progress {
        Progress {
            len,
            pos: Cell::new(0),
            msg: RefCell::new(String::new()),
            start: Instant::now(),
            shown: std::io::stderr().is_terminal(),
        }
    }

    fn draw(&self) {
        if !self.shown {
            return;
        }
        let (pos, len) = (self.pos.get(), self.len.max(1));
        let filled = (pos.min(len) as usize * WIDTH) / len as usize;
        let elapsed = self.start.elapsed().as_secs_f64();
        let eta = if pos > 0 {
            clock((elapsed / pos as f64 * (len - pos.min(len)) as f64) as u64)
        } else {
            "?".into()
        };
        let bar: String = (0..WIDTH)
            .map(|i| match i.cmp(&filled) {
                std::cmp::Ordering::Less => '=',
                std::cmp::Ordering::Equal => '>',
                std::cmp::Ordering::Greater => ' ',
            })
            .collect();
        let mut err = std::io::stderr().lock();
        // `\r` and erase-line keep it one line; nothing to do if stderr has gone away.
        let _ = write!(
            err,
            "\r\x1b[2K[{bar}] {pos}/{} {}  {} < {eta}",
            self.len,
            self.msg.borrow(),
            clock(elapsed as u64)
        );
        let _ = err.flush();
    }

    fn clear(&self) {
        if self.shown {
            let mut err = std::io::stderr().lock();
            let _ = write!(err, "\r\x1b[2K");
            let _ = err.flush();
        }
    }

    /// Names what is being worked on.
    pub fn set_message(&self, msg: String) {
        *self.msg.borrow_mut() = msg;
        self.draw();
    }

    /// `n` more units done.
    pub fn inc(&self, n: u64) {
        self.pos.set(self.pos.get() + n);
        self.draw();
    }

    /// Runs `f` (which prints) with the line cleared, then draws it again.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        self.clear();
        let r = f();
        self.draw();
        r
    }

    /// Prints `line` on stdout, above the progress line.
    pub fn println(&self, line: &str) {
        self.suspend(|| println!("{line}"));
    }

    /// Removes the line: the command is done.
    pub fn finish_and_clear(&self) {
        self.clear();
    }
}
