//! Thread-local settings set for a scope: the value comes back when the scope ends, also when
//! it unwinds (the paths, the precision, the instruction set, checkpointing).

use std::cell::Cell;
use std::thread::LocalKey;

/// Sets `cell` to a value for the life of the guard, restoring the old value after.
pub(crate) struct Scoped<T: Copy + 'static> {
    cell: &'static LocalKey<Cell<T>>,
    old: T,
}

impl<T: Copy + 'static> Scoped<T> {
    /// Sets `cell` to `value` until the guard drops.
    pub(crate) fn set(cell: &'static LocalKey<Cell<T>>, value: T) -> Self {
        let old = cell.with(|c| c.replace(value));
        Self { cell, old }
    }
}

impl<T: Copy + 'static> Drop for Scoped<T> {
    fn drop(&mut self) {
        let old = self.old;
        self.cell.with(|c| c.set(old));
    }
}

/// Runs `f` with `cell` set to `value`, restoring the old value after.
pub(crate) fn with<T: Copy + 'static, R>(
    cell: &'static LocalKey<Cell<T>>,
    value: T,
    f: impl FnOnce() -> R,
) -> R {
    let _scope = Scoped::set(cell, value);
    f()
}
