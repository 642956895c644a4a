//! The crate's error type: every failure names the file and what is wrong with it.

use std::path::{Path, PathBuf};

/// Errors of the dataset readers, the preprocessing cache and the loader.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// The file was read but its content is not what the format requires.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, in words (which field, which value, what was expected).
        reason: String,
    },
    /// An image file is absent.
    #[error("{path}: image not found")]
    MissingImage {
        /// The path that was looked up.
        path: PathBuf,
    },
    /// An image could not be decoded.
    #[error("{path}: cannot decode image: {reason}")]
    ImageDecode {
        /// The file.
        path: PathBuf,
        /// The decoder's message.
        reason: String,
    },
    /// An image has a size the dataset does not allow.
    #[error("{path}: image is {width}x{height}, expected {expected}")]
    ImageSize {
        /// The file.
        path: PathBuf,
        /// Its width in pixels.
        width: u32,
        /// Its height in pixels.
        height: u32,
        /// The size the dataset requires, in words (e.g. "640x480").
        expected: String,
    },
    /// A caller passed arguments that do not fit together (shapes, sizes, indices).
    #[error("invalid argument: {0}")]
    Invalid(String),
    /// A dataset name that is none of ours (at most 40 characters of it).
    #[error("unknown dataset {0:?} (NYU, kitti or kitti_360)")]
    UnknownDataset(String),
    /// A candle tensor operation failed while converting to tensors.
    #[error("tensor conversion: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, DataError>;

impl DataError {
    /// An [`DataError::Io`] for `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// A [`DataError::Format`] for `path` with the reason `reason`.
    pub fn format(path: &Path, reason: impl Into<String>) -> Self {
        DataError::Format {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}

/// The longest [`brief`], in bytes (and three dots).
pub const BRIEF_LEN: usize = 80;

/// `v`'s `Debug` form, cut after [`BRIEF_LEN`] bytes (formatting stops there, so a huge value
/// costs nothing): what an error may quote of a file's contents.
pub fn brief(v: &dyn std::fmt::Debug) -> String {
    capped(format_args!("{v:?}"))
}

/// A text read from a file (a key name, a message quoting one) as an error quotes it: at most
/// [`BRIEF_LEN`] bytes of it, control characters as `?` (a terminal would act on them).
pub fn prefix(k: &str) -> String {
    capped(format_args!("{k}"))
}

/// `args` formatted up to [`BRIEF_LEN`] bytes (and three dots when cut), control characters
/// replaced.
fn capped(args: std::fmt::Arguments) -> String {
    struct Capped {
        text: String,
        cut: bool,
    }
    impl std::fmt::Write for Capped {
        fn write_str(&mut self, s: &str) -> std::fmt::Result {
            for c in s.chars() {
                let c = if c.is_control() { '?' } else { c };
                if self.text.len() + c.len_utf8() > BRIEF_LEN {
                    self.cut = true;
                    return Err(std::fmt::Error);
                }
                self.text.push(c);
            }
            Ok(())
        }
    }
    let mut c = Capped {
        text: String::new(),
        cut: false,
    };
    let _ = std::fmt::write(&mut c, args);
    if c.cut {
        c.text.push_str("...");
    }
    c.text
}

/// Opens `path` for reading when it is a regular file (followed through links): a FIFO
/// would block the open until something writes to it, and a device may never end. The path
/// is checked before the open, so that no device is opened at all (a tape rewinds, a
/// terminal would become the controlling one), and the file opened is checked again, so that
/// one swapped in between cannot slip through; on Unix it is opened without waiting
/// (`O_NONBLOCK`, which reads of a regular file ignore) and never as a terminal.
pub fn open_regular(path: &Path) -> Result<std::fs::File> {
    let refuse = |meta: &std::fs::Metadata| -> Result<()> {
        if meta.is_file() {
            return Ok(());
        }
        let what = if meta.is_dir() {
            "a folder"
        } else {
            "not a regular file"
        };
        Err(DataError::format(
            path,
            format!("{what}, a file was expected"),
        ))
    };
    refuse(&std::fs::metadata(path).map_err(|e| DataError::io(path, e))?)?;
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY);
    }
    let file = options.open(path).map_err(|e| DataError::io(path, e))?;
    refuse(&file.metadata().map_err(|e| DataError::io(path, e))?)?;
    Ok(file)
}

/// Reads the whole of the regular file `path`, refusing one of more than `max` bytes before
/// reading it (and reading at most `max + 1` bytes, should it grow meanwhile).
pub fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let file = open_regular(path)?;
    let too_large = |n: u64| {
        DataError::format(
            path,
            format!("{n} bytes, more than such a file can hold ({max} at most)"),
        )
    };
    let len = file.metadata().map_err(|e| DataError::io(path, e))?.len();
    if len > max {
        return Err(too_large(len));
    }
    let mut bytes = Vec::new();
    bytes
        .try_reserve_exact(len as usize)
        .map_err(|_| DataError::format(path, format!("{len} bytes do not fit in memory")))?;
    file.take(max.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| DataError::io(path, e))?;
    if bytes.len() as u64 > max {
        return Err(too_large(bytes.len() as u64));
    }
    Ok(bytes)
}

/// Opens the temporary sibling that will atomically replace `path` (`atomic-write-file`). It
/// takes the permissions of the file it replaces; a symbolic link's own (0777) are not a
/// file's, so a link is replaced by a file of the default permissions.
pub fn open_atomic(path: &Path) -> std::io::Result<atomic_write_file::AtomicWriteFile> {
    let mut options = atomic_write_file::OpenOptions::new();
    #[cfg(unix)]
    if std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink()) {
        use atomic_write_file::unix::OpenOptionsExt;
        options.preserve_mode(false);
    }
    options.open(path)
}

/// Writes `bytes` to `path` atomically (all of it or nothing: the `atomic-write-file`
/// crate's temporary sibling, fsync and rename, through [`commit_all`]), creating its folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    }
    let mut f = open_atomic(path).map_err(|e| DataError::io(path, e))?;
    f.write_all(bytes).map_err(|e| DataError::io(path, e))?;
    commit_all(vec![(f, path.to_path_buf())]).map_err(|(p, e)| DataError::io(&p, e))
}

/// Moves files written together (each opened by [`open_atomic`] for its path) into place: all
/// of them, or none. With more than one, what each replaces is first kept aside under a hidden
/// sibling (a hard link, or, where the file system has none, the file itself renamed), put
/// back should a later move fail (and a file that was not there is removed again); a path
/// that cannot be kept aside fails the set before anything moves. The error names the path
/// it is about.
pub fn commit_all(
    files: Vec<(atomic_write_file::AtomicWriteFile, PathBuf)>,
) -> std::result::Result<(), (PathBuf, std::io::Error)> {
    if let [_] = files.as_slice() {
        let mut files = files;
        let (f, path) = files.remove(0);
        return f.commit().map_err(|e| (path, e));
    }
    let mut aside: Vec<Aside> = Vec::with_capacity(files.len());
    for (_, path) in &files {
        match Aside::keep(path) {
            Ok(a) => aside.push(a),
            Err(e) => {
                for (a, (_, p)) in aside.iter().zip(&files) {
                    a.restore(p, false);
                }
                return Err((path.clone(), e));
            }
        }
    }
    let paths: Vec<PathBuf> = files.iter().map(|(_, p)| p.clone()).collect();
    for (i, (f, path)) in files.into_iter().enumerate() {
        if let Err(e) = f.commit() {
            // The failed one too: its rename may have happened before the error (a folder
            // that could not be synced).
            for (a, p) in aside.iter().zip(&paths).take(i + 1) {
                a.restore(p, true);
            }
            for (a, p) in aside.iter().zip(&paths).skip(i + 1) {
                a.restore(p, false);
            }
            return Err((path, e));
        }
    }
    for a in &aside {
        a.drop_backup();
    }
    Ok(())
}

/// What [`commit_all`] kept aside of a path it replaces.
enum Aside {
    /// Nothing was there.
    Nothing,
    /// A hard link to what is there.
    Linked(PathBuf),
    /// What was there, renamed.
    Moved(PathBuf),
}

impl Aside {
    fn keep(path: &Path) -> std::io::Result<Self> {
        // A link is kept as a link (linkat and rename do not follow it).
        match std::fs::symlink_metadata(path) {
            Err(_) => return Ok(Aside::Nothing),
            Ok(m) if m.is_dir() => {
                return Err(std::io::Error::other(
                    "it is a folder, which cannot be replaced by a file",
                ))
            }
            Ok(_) => {}
        }
        static SERIAL: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let serial = SERIAL.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        let backup =
            path.with_file_name(format!(".{name}.replaced-{}-{serial}", std::process::id()));
        if std::fs::hard_link(path, &backup).is_ok() {
            return Ok(Aside::Linked(backup));
        }
        std::fs::rename(path, &backup)
            .map_err(|e| std::io::Error::new(e.kind(), format!("it cannot be replaced ({e})")))?;
        Ok(Aside::Moved(backup))
    }

    /// Puts back what `path` held; with `moved`, `path` may hold the new file, which goes.
    fn restore(&self, path: &Path, moved: bool) {
        let _ = match self {
            Aside::Nothing if moved => std::fs::remove_file(path),
            Aside::Nothing => Ok(()),
            // Over the new file, or over the same file (a rename between two links of one
            // file does nothing): the backup name then goes.
            Aside::Linked(b) => std::fs::rename(b, path).and_then(|_| {
                if b.exists() {
                    std::fs::remove_file(b)
                } else {
                    Ok(())
                }
            }),
            Aside::Moved(b) => std::fs::rename(b, path),
        };
    }

    fn drop_backup(&self) {
        if let Aside::Linked(b) | Aside::Moved(b) = self {
            let _ = std::fs::remove_file(b);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn staged(path: &Path, text: &[u8]) -> (atomic_write_file::AtomicWriteFile, PathBuf) {
        let mut f = open_atomic(path).unwrap();
        f.write_all(text).unwrap();
        (f, path.to_path_buf())
    }

    /// The names in `dir`, sorted.
    fn names(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    /// Files committed together replace what was there, or, when one of them cannot be
    /// replaced, change nothing and leave no temporary or backup behind.
    #[test]
    fn files_committed_together_move_all_or_none() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (
            dir.path().join("a"),
            dir.path().join("b"),
            dir.path().join("c"),
        );
        std::fs::write(&a, b"old a").unwrap();
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&a, std::fs::Permissions::from_mode(0o600)).unwrap();
        }
        commit_all(vec![staged(&a, b"new a"), staged(&b, b"new b")]).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"new a");
        assert_eq!(std::fs::read(&b).unwrap(), b"new b");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&a).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600, "the replaced file's permissions");
        }
        // c is a folder: nothing moves.
        std::fs::create_dir(&c).unwrap();
        let (path, e) = commit_all(vec![
            staged(&a, b"a 3"),
            staged(&b, b"b 3"),
            staged(&c, b"c"),
        ])
        .unwrap_err();
        assert_eq!(path, c);
        assert!(e.to_string().contains("cannot be replaced"), "{e}");
        assert_eq!(std::fs::read(&a).unwrap(), b"new a");
        assert_eq!(std::fs::read(&b).unwrap(), b"new b");
        assert_eq!(names(dir.path()), ["a", "b", "c"]);

        // A move that fails after another has happened (here the second file's folder is gone
        // when it moves): the first file's old content is put back.
        let gone = dir.path().join("gone");
        std::fs::create_dir(&gone).unwrap();
        let d = gone.join("d");
        let set = vec![staged(&a, b"a 4"), staged(&d, b"d")];
        // Only where the temporary has no name (O_TMPFILE) is the folder empty to remove.
        if std::fs::remove_dir(&gone).is_ok() {
            let (path, _) = commit_all(set).unwrap_err();
            assert_eq!(path, d);
            assert_eq!(std::fs::read(&a).unwrap(), b"new a");
            assert_eq!(names(dir.path()), ["a", "b", "c"], "no backup stays");
        } else {
            eprintln!("SKIPPED the failed-move case: temporaries here have names");
        }
    }
}
