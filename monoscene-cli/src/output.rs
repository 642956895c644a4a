//! Files the commands write: `.npy` arrays, JSON, and any set of files that must appear all
//! together or not at all ([`OutputSet`]).

use anyhow::{bail, Context, Result};
use atomic_write_file::AtomicWriteFile;
use monoscene::data::error::open_atomic;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Files written together: each is written to a temporary sibling (`atomic-write-file`) as it
/// is staged; [`OutputSet::commit`] moves them into place only once every one is written, so
/// a failure leaves none of them (and no temporary file) behind.
#[derive(Default)]
pub struct OutputSet {
    /// Written, uncommitted files and their destinations, in staging order (dropping one
    /// removes its temporary file).
    staged: Vec<(AtomicWriteFile, PathBuf)>,
}

/// Refuses an output path that exists as anything but a regular file (or a link, which the
/// rename replaces, leaving its target alone): a folder, or a device such as `/dev/full`
/// that the rename would replace.
pub fn check_destination(path: &Path) -> Result<()> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_dir() => {
            bail!(
                "{}: is a folder, so this output cannot be written",
                path.display()
            )
        }
        Ok(m) if !m.is_file() && !m.file_type().is_symlink() => bail!(
            "{}: exists and is not a regular file, so this output cannot be written",
            path.display()
        ),
        _ => Ok(()),
    }
}

/// Refuses `path`, given to `flag` as a file to write, when it names a folder: one that exists,
/// or any path ending in `/` (which would otherwise become a file of the folder's name).
pub fn check_file_arg(flag: &str, path: &Path) -> Result<()> {
    if path.as_os_str().to_string_lossy().ends_with('/') || path.is_dir() {
        bail!(
            "{flag} {}: a folder; name the file to write",
            path.display()
        );
    }
    Ok(())
}

/// Refuses an output that is one of the command's inputs (the same file through any links,
/// [`Inputs`]): writing it would replace what the command reads.
pub fn check_not_input(path: &Path, inputs: &Inputs) -> Result<()> {
    let Some(c) = resolve(path) else {
        return Ok(());
    };
    let exists = std::fs::symlink_metadata(path).is_ok();
    if inputs.files.binary_search(&c).is_ok()
        || (exists && inputs.folders.iter().any(|d| c.starts_with(d)))
        || inputs.filled.iter().any(|d| c.starts_with(d))
    {
        bail!(
            "{}: is an input of this command, and writing it would replace it; choose another \
             output",
            path.display()
        );
    }
    Ok(())
}

/// `path` made canonical as far as it exists (links followed), the rest of it appended with
/// its `..` taken lexically (what does not exist holds no links): where a file not yet
/// written will be.
fn resolve(path: &Path) -> Option<PathBuf> {
    use std::path::Component;
    let mut out = PathBuf::new();
    // How many of the last components of `out` do not exist.
    let mut missing = 0usize;
    for c in std::path::absolute(path).ok()?.components() {
        match c {
            Component::Prefix(_) | Component::RootDir => out.push(c.as_os_str()),
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
                missing = missing.saturating_sub(1);
            }
            Component::Normal(name) => {
                out.push(name);
                if missing > 0 {
                    missing += 1;
                } else {
                    match out.canonicalize() {
                        Ok(c) => out = c,
                        Err(_) => missing = 1,
                    }
                }
            }
        }
    }
    Some(out)
}

/// The files a command reads, as [`check_not_input`] compares them (canonical, sorted), and
/// the folders whose every file it may read (a dataset).
pub struct Inputs {
    files: Vec<PathBuf>,
    folders: Vec<PathBuf>,
    filled: Vec<PathBuf>,
}

impl Inputs {
    /// The existing files among `paths`.
    pub fn new<'a>(paths: impl IntoIterator<Item = &'a Path>) -> Self {
        let mut files: Vec<PathBuf> = paths
            .into_iter()
            .filter_map(|p| p.canonicalize().ok())
            .collect();
        files.sort();
        Self {
            files,
            folders: Vec::new(),
            filled: Vec::new(),
        }
    }

    /// These files, and every file already in one of `folders` (a dataset's).
    pub fn with_folders<'a>(mut self, folders: impl IntoIterator<Item = &'a Path>) -> Self {
        self.folders = folders
            .into_iter()
            .filter_map(|p| p.canonicalize().ok())
            .collect();
        self
    }

    /// And every file in `folder`, now or later: a cache the command fills as it reads.
    pub fn with_cache(mut self, folder: Option<&Path>) -> Self {
        self.filled = folder.and_then(resolve).into_iter().collect();
        self
    }
}

/// The folder of a command's outputs, created with its missing parents, and removed again (the
/// top-most folder it created, with what is in it) unless [`OutDir::keep`] is called: a failed
/// command leaves no empty folders behind. Each of `files` (outputs to go in it) is checked to
/// be writable before the work that fills it: a temporary sibling of each is made and removed.
pub struct OutDir {
    created: Option<PathBuf>,
}

impl OutDir {
    /// Creates `dir` (a file's parent; the working directory when empty) and checks `files`.
    pub fn create(dir: &Path, files: &[&Path]) -> Result<Self> {
        // `new/..` names the folder it is in: nothing is made for it.
        let resolved = resolve(dir);
        let dir = resolved.as_deref().unwrap_or(dir);
        let created = missing_folders(dir).pop();
        // The guard first: a creation that fails half-way is undone too.
        let guard = Self { created };
        if !dir.as_os_str().is_empty() {
            crate::common::out_dir(dir)?;
        }
        for f in files {
            check_destination(f)?;
            open_atomic(f).with_context(|| format!("writing {}", f.display()))?;
        }
        Ok(guard)
    }

    /// The command succeeded: its folders stay.
    pub fn keep(mut self) {
        self.created = None;
    }
}

impl Drop for OutDir {
    fn drop(&mut self) {
        if let Some(d) = self.created.take() {
            let _ = std::fs::remove_dir_all(d);
        }
    }
}

/// The folders `create_dir_all(dir)` would make: `dir` and its missing parents, the deepest
/// first. Missing, not merely dangling: a link to an unmounted drive is the user's.
fn missing_folders(dir: &Path) -> Vec<PathBuf> {
    dir.ancestors()
        .filter(|d| !d.as_os_str().is_empty())
        .take_while(|d| std::fs::symlink_metadata(d).is_err())
        .map(Path::to_path_buf)
        .collect()
}

/// The folder `path` is written in (empty for the working directory).
pub fn parent(path: &Path) -> &Path {
    path.parent().unwrap_or(Path::new(""))
}

impl OutputSet {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Writes `bytes` to the temporary file that will become `path`.
    pub fn stage_bytes(&mut self, path: &Path, bytes: &[u8]) -> Result<()> {
        check_destination(path)?;
        let mut f = open_atomic(path).with_context(|| format!("writing {}", path.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", path.display()))?;
        self.staged.push((f, path.to_path_buf()));
        Ok(())
    }

    /// Moves every staged file into place (each synced, renamed, its folder synced) and
    /// returns the destinations. Every destination is checked before the first one moves;
    /// should a move still fail, what the files already moved replaced is put back
    /// ([`monoscene::data::error::commit_all`]).
    pub fn commit(mut self) -> Result<Vec<PathBuf>> {
        if let Some(e) = self
            .staged
            .iter()
            .find_map(|(_, dst)| check_destination(dst).err())
        {
            return Err(e);
        }
        let _moving = crate::interrupt::moving();
        let staged = std::mem::take(&mut self.staged);
        let done: Vec<PathBuf> = staged.iter().map(|(_, d)| d.clone()).collect();
        monoscene::data::error::commit_all(staged)
            .map_err(|(p, e)| anyhow::Error::new(e).context(format!("writing {}", p.display())))?;
        Ok(done)
    }
}

/// A command's many outputs (a batch of images, a dataset's caches) written into a hidden
/// folder inside the folder they go to, laid out as there, and moved into place together by
/// [`Staging::commit`]: the command leaves all of them or none, without holding a file open
/// per output as an [`OutputSet`] does. Dropped uncommitted, the folder goes with its files.
pub struct Staging {
    dir: tempfile::TempDir,
    root: PathBuf,
    /// Removes `dir` too should the command be stopped.
    _unfinished: crate::interrupt::Unfinished,
}

/// Folders deeper than this inside a staging folder are none of ours.
const STAGING_DEPTH: usize = 8;

impl Staging {
    /// A staging folder in `root` (an existing folder; the working directory when empty).
    pub fn new(root: &Path) -> Result<Self> {
        let at = if root.as_os_str().is_empty() {
            Path::new(".")
        } else {
            root
        };
        let dir = tempfile::Builder::new()
            .prefix(".monoscene-staging-")
            .tempdir_in(at)
            .with_context(|| format!("writing in {}", root.display()))?;
        let unfinished = crate::interrupt::Unfinished::new(dir.path().to_path_buf());
        Ok(Self {
            dir,
            root: root.to_path_buf(),
            _unfinished: unfinished,
        })
    }

    /// Where to write the outputs: a path under it goes to the same path under the root.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// Moves every file written under [`Staging::dir`] to its place under the root and
    /// returns the destinations, sorted. Every destination is checked before the first one
    /// moves; should a move still fail, the files already moved are removed again.
    pub fn commit(self) -> Result<Vec<PathBuf>> {
        let mut files = Vec::new();
        staged_files(self.dir.path(), Path::new(""), 0, &mut files)?;
        files.sort();
        for rel in &files {
            let dst = self.root.join(rel);
            check_destination(&dst)?;
            // Every folder on the way is one, or missing (then made).
            for d in parent(rel)
                .ancestors()
                .filter(|d| !d.as_os_str().is_empty())
            {
                let d = self.root.join(d);
                if std::fs::symlink_metadata(&d).is_ok() && !d.is_dir() {
                    bail!(
                        "{}: not a folder, so {} cannot be written",
                        d.display(),
                        dst.display()
                    );
                }
            }
        }
        let _moving = crate::interrupt::moving();
        // Files replaced are kept here until every move is done, to be put back otherwise.
        let replaced = self.dir.path().join(".replaced");
        let mut moves = Moves::default();
        for (i, rel) in files.iter().enumerate() {
            let dst = self.root.join(rel);
            if let Err(e) = moves.replace(&self.dir.path().join(rel), &dst, &replaced, i) {
                moves.undo();
                return Err(e).with_context(|| format!("writing {}", dst.display()));
            }
        }
        // The staged files were synced when written; the renames are made durable here.
        let mut folders: Vec<&Path> = moves.done.iter().map(|(d, _)| parent(d)).collect();
        folders.dedup();
        #[cfg(unix)]
        for f in folders {
            let at = if f.as_os_str().is_empty() {
                Path::new(".")
            } else {
                f
            };
            std::fs::File::open(at)
                .and_then(|d| d.sync_all())
                .with_context(|| format!("writing in {}", f.display()))?;
        }
        Ok(moves.done.into_iter().map(|(d, _)| d).collect())
    }
}

/// The moves of a [`Staging::commit`] so far, to be undone should one fail: the files moved
/// in (and the ones they replaced, kept aside), and the folders made for them.
#[derive(Default)]
struct Moves {
    done: Vec<(PathBuf, Option<PathBuf>)>,
    made: Vec<PathBuf>,
}

impl Moves {
    /// Moves `from` to `to`, keeping a file it replaces as `aside/i`.
    fn replace(&mut self, from: &Path, to: &Path, aside: &Path, i: usize) -> std::io::Result<()> {
        let folder = parent(to);
        let missing = missing_folders(folder);
        std::fs::create_dir_all(folder)?;
        self.made.extend(missing.into_iter().rev());
        let kept = match std::fs::symlink_metadata(to) {
            Ok(_) => {
                std::fs::create_dir_all(aside)?;
                let k = aside.join(i.to_string());
                std::fs::rename(to, &k)?;
                Some(k)
            }
            Err(_) => None,
        };
        if let Err(e) = std::fs::rename(from, to) {
            if let Some(k) = &kept {
                let _ = std::fs::rename(k, to);
            }
            return Err(e);
        }
        self.done.push((to.to_path_buf(), kept));
        Ok(())
    }

    /// Puts everything back as it was.
    fn undo(&mut self) {
        for (to, kept) in self.done.drain(..).rev() {
            let _ = std::fs::remove_file(&to);
            if let Some(k) = kept {
                let _ = std::fs::rename(k, &to);
            }
        }
        for d in self.made.drain(..).rev() {
            let _ = std::fs::remove_dir(d);
        }
    }
}

/// The files under `dir` (a staging folder, `rel` inside it), as paths relative to it.
fn staged_files(dir: &Path, rel: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
    let here = dir.join(rel);
    let read = |e| anyhow::Error::from(e).context(format!("reading {}", here.display()));
    for entry in std::fs::read_dir(&here).map_err(read)? {
        let entry = entry.map_err(read)?;
        let kind = entry.file_type().map_err(read)?;
        let name = rel.join(entry.file_name());
        if kind.is_dir() {
            if depth >= STAGING_DEPTH {
                bail!("{}: folders too deep to be outputs", here.display());
            }
            staged_files(dir, &name, depth + 1, out)?;
        } else if kind.is_file() {
            out.push(name);
        }
    }
    Ok(())
}

/// Writes one file atomically (an [`OutputSet`] of one).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut set = OutputSet::new();
    set.stage_bytes(path, bytes)?;
    set.commit().map(|_| ())
}

/// Saves an image as PNG atomically.
pub fn save_png(img: &image::RgbImage, path: &Path) -> Result<()> {
    write_atomic(path, &monoscene::view::png(img)?)
}

/// A C-order `.npy` array of `dtype` (`|u1` or `<f4`) with raw little-endian `data`, as bytes:
/// candle's `Tensor::write_npy` writes only to a path, and an output set stages bytes so that
/// all of a command's files appear together (the tests read ours back with candle's reader).
fn npy(dtype: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let tuple = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '{dtype}', 'fortran_order': False, 'shape': {tuple}, }}");
    // Magic (6) + version (2) + length (2) + header + '\n', padded to a multiple of 64.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.div_ceil(64) * 64 - unpadded));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// A `u8` `.npy` array.
pub fn npy_u8(shape: &[usize], data: &[u8]) -> Vec<u8> {
    npy("|u1", shape, data)
}

/// An `f32` `.npy` array.
pub fn npy_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    npy("<f4", shape, &bytes)
}

/// Writes pretty JSON.
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    write_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_readable() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        write_atomic(&p, &npy_u8(&[2, 3, 4], &[7u8; 24])).unwrap();
        let b = std::fs::read(&p).unwrap();
        assert_eq!(&b[..6], b"\x93NUMPY");
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let h = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        assert!(
            h.contains("'shape': (2, 3, 4)") && h.contains("'|u1'"),
            "{h}"
        );
        assert_eq!(b.len(), 10 + hl + 24);
        // candle's reader agrees, for both dtypes.
        let t = candle_core::Tensor::read_npy(&p).unwrap();
        assert_eq!(t.dims(), [2, 3, 4]);
        assert_eq!(t.flatten_all().unwrap().to_vec1::<u8>().unwrap(), [7u8; 24]);
        let f = dir.path().join("f.npy");
        write_atomic(&f, &npy_f32(&[3], &[1.5, -2.0, 0.25])).unwrap();
        let t = candle_core::Tensor::read_npy(&f).unwrap();
        assert_eq!(t.to_vec1::<f32>().unwrap(), [1.5, -2.0, 0.25]);
    }

    #[test]
    fn a_staging_folder_moves_all_its_files_or_none() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let stage = |files: &[&str]| {
            let s = Staging::new(root).unwrap();
            for f in files {
                let p = s.dir().join(f);
                std::fs::create_dir_all(parent(&p)).unwrap();
                std::fs::write(&p, f.as_bytes()).unwrap();
            }
            s
        };
        // Dropped uncommitted: nothing stays, not even the staging folder.
        drop(stage(&["a/x"]));
        assert_eq!(std::fs::read_dir(root).unwrap().count(), 0);
        // A destination in the way stops the commit before the first move.
        std::fs::create_dir_all(root.join("b/y")).unwrap();
        assert!(stage(&["a/x", "b/y"]).commit().is_err());
        assert!(!root.join("a").exists());
        assert_eq!(std::fs::read_dir(root).unwrap().count(), 1, "only b");
        std::fs::remove_dir(root.join("b/y")).unwrap();
        let done = stage(&["b/y", "a/x", "z"]).commit().unwrap();
        assert_eq!(done, [root.join("a/x"), root.join("b/y"), root.join("z")]);
        assert_eq!(std::fs::read(root.join("b/y")).unwrap(), b"b/y");
        assert_eq!(std::fs::read_dir(root).unwrap().count(), 3, "a, b and z");
    }

    #[test]
    fn a_path_through_a_missing_folder_and_back_is_the_input_it_names() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("m.safetensors");
        std::fs::write(&input, b"x").unwrap();
        let inputs = Inputs::new([input.as_path()]);
        let sneaky = dir.path().join("nope/../m.safetensors");
        assert!(check_not_input(&sneaky, &inputs).is_err());
        assert!(check_not_input(&dir.path().join("nope/a/../../m.safetensors"), &inputs).is_err());
        assert!(check_not_input(&dir.path().join("nope/m.safetensors"), &inputs).is_ok());
        // Nothing is made for `nope/..`, and a dangling link is never removed as made.
        drop(OutDir::create(&dir.path().join("nope/.."), &[]).unwrap());
        assert!(!dir.path().join("nope").exists());
        #[cfg(unix)]
        {
            let link = dir.path().join("usb");
            std::os::unix::fs::symlink(dir.path().join("unmounted"), &link).unwrap();
            assert!(OutDir::create(&link, &[]).is_err());
            assert!(std::fs::symlink_metadata(&link).is_ok(), "the link stays");
        }
    }

    #[test]
    fn moves_undone_put_back_what_they_replaced() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        std::fs::create_dir_all(root.join("a")).unwrap();
        std::fs::write(root.join("a/x"), b"old").unwrap();
        std::fs::write(root.join("new"), b"new").unwrap();
        let aside = root.join("aside");
        let mut moves = Moves::default();
        moves
            .replace(&root.join("new"), &root.join("a/x"), &aside, 0)
            .unwrap();
        assert_eq!(std::fs::read(root.join("a/x")).unwrap(), b"new");
        // The next move fails (nothing to move) after making its folders: all is undone.
        let missing = root.join("gone");
        assert!(moves
            .replace(&missing, &root.join("c/d/y"), &aside, 1)
            .is_err());
        moves.undo();
        assert_eq!(std::fs::read(root.join("a/x")).unwrap(), b"old");
        assert!(!root.join("c").exists());
    }

    #[test]
    fn an_output_set_is_written_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("x.npy"), dir.path().join("x.ply"));
        std::fs::create_dir(&b).unwrap();
        let mut set = OutputSet::new();
        set.stage_bytes(&a, b"a").unwrap();
        // The folder in the way is found when staging, and dropping the set cleans up.
        assert!(set.stage_bytes(&b, b"b").is_err());
        drop(set);
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(left.len(), 1, "only the folder stays: {left:?}");
        // A folder that appears after staging stops the commit before any rename.
        std::fs::remove_dir(&b).unwrap();
        let mut set = OutputSet::new();
        set.stage_bytes(&a, b"a").unwrap();
        set.stage_bytes(&b, b"b").unwrap();
        std::fs::create_dir(&b).unwrap();
        assert!(set.commit().is_err());
        assert!(!a.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        std::fs::remove_dir(&b).unwrap();
        let mut set = OutputSet::new();
        set.stage_bytes(&a, b"a").unwrap();
        set.stage_bytes(&b, b"b").unwrap();
        assert_eq!(set.commit().unwrap(), vec![a.clone(), b.clone()]);
        assert_eq!(std::fs::read(&b).unwrap(), b"b");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }
}
