//! What a command stopped by Ctrl-C, SIGTERM or SIGHUP leaves: the outputs it had finished,
//! never part of a set of them nor a staging folder. A thread of its own waits for the signal,
//! waits for outputs moving into place, removes the staging folders and ends the process by
//! the signal's default action, as the shell expects of a stopped command. A signal ignored at
//! the start (`nohup`'s SIGHUP, a background job's SIGINT) stays ignored. Files being written
//! are `atomic-write-file`'s unnamed temporaries on Linux, which vanish with the process.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

/// Folders to remove should the command be stopped, by registration number.
static UNFINISHED: Mutex<Vec<(u64, PathBuf)>> = Mutex::new(Vec::new());
static NEXT: AtomicU64 = AtomicU64::new(0);
/// Held while outputs move into place: a stop waits for the moves to end.
static MOVING: Mutex<()> = Mutex::new(());

fn lock<T>(m: &'static Mutex<T>) -> MutexGuard<'static, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Stops the command on SIGINT, SIGTERM and SIGHUP as the module says. Where the signals
/// cannot be watched, they keep their default action.
#[cfg(unix)]
pub fn install() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let watched: Vec<i32> = [SIGINT, SIGTERM, SIGHUP]
        .into_iter()
        .filter(|&s| !ignored(s))
        .collect();
    let Ok(mut signals) = signal_hook::iterator::Signals::new(&watched) else {
        return;
    };
    std::thread::spawn(move || {
        if let Some(signal) = signals.forever().next() {
            stop(signal);
        }
    });
}

/// Elsewhere the signals keep their default action.
#[cfg(not(unix))]
pub fn install() {}

/// Whether `signal` is ignored (SIG_IGN) in this process.
#[cfg(unix)]
fn ignored(signal: i32) -> bool {
    // SAFETY: reads the disposition only (a null new action); `old` is plain data.
    unsafe {
        let mut old: libc::sigaction = std::mem::zeroed();
        libc::sigaction(signal, std::ptr::null(), &mut old) == 0
            && old.sa_sigaction == libc::SIG_IGN
    }
}

#[cfg(unix)]
fn stop(signal: i32) {
    let _moving = lock(&MOVING);
    let unfinished = lock(&UNFINISHED);
    // The latest first: one folder may be inside another.
    for (_, dir) in unfinished.iter().rev() {
        let _ = std::fs::remove_dir_all(dir);
    }
    if !unfinished.is_empty() {
        eprintln!("interrupted: the outputs not finished were removed");
    }
    // Ends the process as the signal would have (exit status 128 + signal to a shell).
    let _ = signal_hook::low_level::emulate_default_handler(signal);
    std::process::exit(128 + signal);
}

/// A folder removed should the command be stopped while the guard lives.
pub struct Unfinished(u64);

impl Unfinished {
    /// Registers `dir` (made by this command, holding only what it wrote).
    pub fn new(dir: PathBuf) -> Self {
        let id = NEXT.fetch_add(1, Ordering::Relaxed);
        lock(&UNFINISHED).push((id, dir));
        Self(id)
    }
}

impl Drop for Unfinished {
    fn drop(&mut self) {
        lock(&UNFINISHED).retain(|(id, _)| *id != self.0);
    }
}

/// Holds a stop off while the guard lives: outputs moving into place move all or none.
pub fn moving() -> MutexGuard<'static, ()> {
    lock(&MOVING)
}
