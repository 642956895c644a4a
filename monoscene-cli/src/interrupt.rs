//! What a command stopped by Ctrl-C, SIGTERM or SIGHUP leaves: the outputs it had finished,
//! never part of a set of them, a staging folder, or a folder it made for outputs it had not
//! written yet. The handler (on `ctrlc`'s own thread) waits for outputs moving into place,
//! removes the folders registered as unfinished and exits with 130, as a shell reports SIGINT.
//! Files being written vanish with the process (`atomic-write-file`'s unnamed temporaries).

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

/// Stops the command on the signals a user or a scheduler sends as [`stop`] does. Where the
/// handler cannot be set, the signals keep their default action.
pub fn install() {
    let _ = ctrlc::set_handler(stop);
}

fn stop() {
    let _moving = lock(&MOVING);
    let unfinished = lock(&UNFINISHED);
    // The latest first: a staging folder inside a folder made for the outputs.
    for (_, dir) in unfinished.iter().rev() {
        let _ = std::fs::remove_dir_all(dir);
    }
    match unfinished.is_empty() {
        true => eprintln!("interrupted"),
        false => eprintln!("interrupted: the outputs not finished were removed"),
    }
    std::process::exit(130);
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
