//! A run folder: its checkpoint (weights, optimizer state and the loop's position in one
//! file, so that they agree by construction), `metrics.jsonl`, the lock that keeps the
//! folder to one process, and the exact resumption of a killed run.

use crate::train::{save_weights_of, Result, TrainError, Trainer};
use monoscene_model::weights::SafetensorsFile;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

/// The largest step, epoch or batch count a run state may hold (the optimiser's steps are
/// counted in an i32 as well).
const MAX_COUNT: usize = i32::MAX as usize;

/// The checkpoint's metadata key of the [`RunState`] (JSON).
pub const RUN_STATE_KEY: &str = "monoscene_run_state";

/// A run state is five numbers: more than this is not one of ours.
const MAX_STATE_BYTES: usize = 4 << 10;

/// `metrics.jsonl` is read within this size (a record of a few hundred bytes a step: a
/// million steps and more) ...
const MAX_METRICS_BYTES: u64 = 1 << 28;

/// ... and a line of it within this one (a longer one is no record of ours, and dropped).
const MAX_RECORD_BYTES: usize = 64 << 10;

/// Where a run is; stored in every checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Optimisation steps done.
    pub step: usize,
    /// Current epoch.
    pub epoch: usize,
    /// Batches of the current epoch done.
    pub batch_in_epoch: usize,
    /// Best validation mIoU so far (-1 before the first validation).
    pub best_miou: f64,
    /// Seconds spent training (steps only).
    pub train_seconds: f64,
    /// The data-parallel ranks the run trains on (1: one process); a run resumes on as many.
    #[serde(default = "one_rank")]
    pub ranks: usize,
}

fn one_rank() -> usize {
    1
}

impl Default for RunState {
    fn default() -> Self {
        Self {
            step: 0,
            epoch: 0,
            batch_in_epoch: 0,
            best_miou: -1.0,
            train_seconds: 0.0,
            ranks: 1,
        }
    }
}

impl RunState {
    /// The state `json` holds, with every number in the range a run can reach.
    fn parse(json: &str) -> Option<Self> {
        if json.len() > MAX_STATE_BYTES {
            return None;
        }
        let s: Self = serde_json::from_str(json).ok()?;
        let counts_ok = [s.step, s.epoch, s.batch_in_epoch, s.ranks]
            .iter()
            .all(|&n| n <= MAX_COUNT);
        let ok = counts_ok
            && (-1.0..=1.0).contains(&s.best_miou)
            && s.train_seconds >= 0.0
            && s.train_seconds.is_finite();
        ok.then_some(s)
    }
}

/// The files of a run folder.
#[derive(Clone, Debug)]
pub struct RunDir {
    /// The folder.
    pub dir: PathBuf,
}

/// A run folder held by this process ([`RunDir::lock`]); released when dropped or when the
/// process ends, however it ends.
#[derive(Debug)]
pub struct RunLock {
    file: Option<std::fs::File>,
    path: PathBuf,
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Removed while still held: a process waiting on this file finds it replaced and
        // takes the new one ([`RunDir::lock`]).
        let _ = std::fs::remove_file(&self.path);
        self.file.take();
    }
}

impl RunDir {
    /// The run folder `dir` (created).
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        Ok(Self::at(dir))
    }

    /// The run folder `dir`, as it is (nothing created).
    pub fn at(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
        }
    }

    /// Every file the run writes here: its checkpoint, the weights' copies, its log and
    /// its lock.
    pub fn files(&self) -> [PathBuf; 5] {
        [
            self.checkpoint_file(),
            self.last(),
            self.best(),
            self.metrics(),
            self.lock_file(),
        ]
    }

    /// `checkpoint.safetensors`: what a resumed run starts from.
    pub fn checkpoint_file(&self) -> PathBuf {
        self.dir.join("checkpoint.safetensors")
    }

    /// `last.safetensors`: the weights of the last checkpoint, a model file of its own.
    pub fn last(&self) -> PathBuf {
        self.dir.join("last.safetensors")
    }

    /// `best.safetensors`: the weights of the best validation so far.
    pub fn best(&self) -> PathBuf {
        self.dir.join("best.safetensors")
    }

    /// `metrics.jsonl`.
    pub fn metrics(&self) -> PathBuf {
        self.dir.join("metrics.jsonl")
    }

    /// `train.lock`: held by the process that trains in the folder.
    pub fn lock_file(&self) -> PathBuf {
        self.dir.join("train.lock")
    }

    /// Whether the folder holds a checkpoint to resume (or one of a checkpoint layout
    /// this version cannot resume: [`RunDir::resume`] says so).
    pub fn has_checkpoint(&self) -> bool {
        [self.checkpoint_file(), self.dir.join("state.json")]
            .iter()
            .any(|p| p.symlink_metadata().is_ok())
    }

    /// Takes the folder for this process (an advisory lock on `train.lock`, which holds
    /// its process id): a second process, a `train` or a `--resume`, is refused with a
    /// message naming the holder. A process that dies keeps nothing.
    pub fn lock(&self) -> Result<RunLock> {
        let p = self.lock_file();
        // A holder may remove the file as it ends: the file locked must be the one named.
        for _ in 0..8 {
            if p.symlink_metadata().is_ok_and(|m| !m.is_file()) {
                return Err(monoscene_data::DataError::format(&p, "not a regular file").into());
            }
            let mut file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&p)
                .map_err(io(&p))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => {
                    let mut text = String::new();
                    let _ = Read::by_ref(&mut file).take(32).read_to_string(&mut text);
                    let pid: String = text.trim().chars().filter(char::is_ascii_digit).collect();
                    let holder = match pid.is_empty() {
                        true => "another process".to_string(),
                        false => format!("process {pid}"),
                    };
                    return Err(TrainError::Invalid(format!(
                        "{}: in use by {holder}, which trains in this folder; wait for it to \
                         end, or choose another folder",
                        self.dir.display()
                    )));
                }
                Err(std::fs::TryLockError::Error(e)) => return Err(io(&p)(e)),
            }
            if !same_file(&file, &p) {
                continue;
            }
            file.set_len(0).map_err(io(&p))?;
            writeln!(file, "{}", std::process::id()).map_err(io(&p))?;
            return Ok(RunLock {
                file: Some(file),
                path: p,
            });
        }
        Err(TrainError::Invalid(format!(
            "{}: its lock file keeps being replaced",
            p.display()
        )))
    }

    /// Prepares the folder for a new run: the temporary files of a killed process and the
    /// files of a run that never reached its first checkpoint (its log, its weights) are
    /// removed; `others` names further files of ours (a front end's) whose temporaries go
    /// too. Call it holding the lock, in a folder without a checkpoint.
    pub fn start(&self, others: &[&str]) -> Result<()> {
        self.remove_leftovers(others)?;
        for p in [self.metrics(), self.last(), self.best()] {
            match std::fs::remove_file(&p) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(&p)(e)),
                _ => {}
            }
        }
        Ok(())
    }

    /// Removes the temporary files our atomic writes leave where a process is killed on a
    /// file system without unnamed temporary files (`.NAME.XXXXXX` beside `NAME`), for
    /// the run's files and `others`.
    pub fn remove_leftovers(&self, others: &[&str]) -> Result<()> {
        let mut names: Vec<String> = self
            .files()
            .iter()
            .filter_map(|p| p.file_name()?.to_str().map(str::to_string))
            .collect();
        names.extend(others.iter().map(|s| s.to_string()));
        let entries = match std::fs::read_dir(&self.dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(io(&self.dir)(e)),
        };
        for entry in entries {
            let entry = entry.map_err(io(&self.dir))?;
            let Some(name) = entry.file_name().to_str().map(str::to_string) else {
                continue;
            };
            let ours = names.iter().any(|n| is_temporary_of(&name, n));
            if ours && entry.file_type().is_ok_and(|t| t.is_file()) {
                std::fs::remove_file(entry.path()).map_err(io(&entry.path()))?;
            }
        }
        Ok(())
    }

    /// Appends `record` as a line of `metrics.jsonl`.
    pub(crate) fn append(&self, record: &serde_json::Value) -> Result<()> {
        let p = self.metrics();
        // Opening a FIFO to write would wait for a reader.
        if std::fs::metadata(&p).is_ok_and(|m| !m.is_file()) {
            return Err(monoscene_data::DataError::format(&p, "not a regular file").into());
        }
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&p)
            .map_err(io(&p))?;
        writeln!(f, "{record}").map_err(io(&p))
    }

    /// Writes the checkpoint (weights, optimizer state and `state` in one file, atomically),
    /// then `last.safetensors`, the users' copy of its weights.
    pub fn checkpoint(&self, trainer: &Trainer, state: &RunState) -> Result<()> {
        let json = serde_json::to_string(state)?;
        trainer.save_checkpoint(&self.checkpoint_file(), &[(RUN_STATE_KEY, json)])?;
        save_weights_of(trainer, &self.last())
    }

    /// Restores a killed run of `batches_per_epoch` batches an epoch from its checkpoint
    /// (weights, optimizer, position), or from step 0 when it was killed before its first;
    /// `metrics.jsonl` is cut back to the records of the steps the checkpoint includes,
    /// once everything else is checked, and the temporary files of a killed process are
    /// removed (of the run's files and `others`).
    pub fn resume(
        &self,
        trainer: &mut Trainer,
        batches_per_epoch: usize,
        others: &[&str],
    ) -> Result<RunState> {
        let restored = self.restore(trainer, batches_per_epoch)?;
        let found = restored.is_some();
        let state = if let Some(state) = restored {
            state
        } else if self.has_checkpoint() {
            return Err(TrainError::Invalid(format!(
                "{}: a checkpoint of an earlier version (state.json, optimizer.safetensors), \
                 which this one cannot resume; start a new run from its weights with --init {}",
                self.dir.display(),
                self.last().display()
            )));
        } else {
            // Killed before its first checkpoint: what it wrote is started again.
            self.start(others)?;
            return Ok(RunState::default());
        };
        self.remove_leftovers(others)?;
        let state = self.cut_metrics(state)?;
        if found {
            // The users' copy may be one checkpoint behind where the process was killed.
            save_weights_of(trainer, &self.last())?;
        }
        Ok(state)
    }

    /// Restores `trainer` from the run's checkpoint, reading only, and returns the state it
    /// was written at (`None` without one): what every rank of a data-parallel run does when
    /// it resumes, rank 0 through [`RunDir::resume`]. A run is resumed on as many ranks as it
    /// trains on (this thread's [`monoscene_model::dist`] group, else one).
    pub fn restore(
        &self,
        trainer: &mut Trainer,
        batches_per_epoch: usize,
    ) -> Result<Option<RunState>> {
        let Some((file, state)) = self.saved()? else {
            return Ok(None);
        };
        // The batches' shares, and with them batch norm's statistics, depend on the count.
        let ranks = monoscene_model::dist::current().map_or(1, |g| g.size());
        if state.ranks != ranks {
            return Err(TrainError::Invalid(format!(
                "{}: the run trains on {} rank{}; resume it on as many (this is {ranks})",
                self.dir.display(),
                state.ranks,
                if state.ranks == 1 { "" } else { "s" }
            )));
        }
        check_position(&state, batches_per_epoch, &self.checkpoint_file())?;
        trainer.restore_checkpoint(&file)?;
        Ok(Some(state))
    }

    fn saved(&self) -> Result<Option<(SafetensorsFile, RunState)>> {
        let p = self.checkpoint_file();
        if p.symlink_metadata().is_err() {
            return Ok(None);
        }
        let file = SafetensorsFile::open(&p)?;
        let state = file
            .metadata()
            .get(RUN_STATE_KEY)
            .and_then(|j| RunState::parse(j))
            .ok_or_else(|| {
                TrainError::Invalid(format!(
                    "{}: its metadata holds no run state, or not a run state that a run \
                     reaches: not a checkpoint of a run",
                    p.display()
                ))
            })?;
        Ok(Some((file, state)))
    }

    /// Keeps the records of `metrics.jsonl` that the checkpoint at `state` includes, and
    /// takes the best mIoU of the validations kept.
    fn cut_metrics(&self, mut state: RunState) -> Result<RunState> {
        let m = self.metrics();
        let file = match monoscene_data::error::open_regular(&m) {
            Ok(f) => f,
            Err(monoscene_data::DataError::Io { source, .. })
                if source.kind() == std::io::ErrorKind::NotFound =>
            {
                return Ok(state)
            }
            Err(e) => return Err(e.into()),
        };
        let len = file.metadata().map_err(io(&m))?.len();
        if len > MAX_METRICS_BYTES {
            return Err(monoscene_data::DataError::format(
                &m,
                format!("{len} bytes, more than a run's log holds ({MAX_METRICS_BYTES} at most)"),
            )
            .into());
        }
        let mut out = monoscene_data::error::open_atomic(&m).map_err(io(&m))?;
        let mut reader = BufReader::new(file.take(MAX_METRICS_BYTES));
        let mut line = Vec::new();
        while let Some(fits) =
            next_line(&mut reader, &mut line, MAX_RECORD_BYTES).map_err(io(&m))?
        {
            if !fits {
                continue;
            }
            let Ok(r) = serde_json::from_slice::<Record>(&line) else {
                continue;
            };
            let step = r.step.map_or(usize::MAX, |s| s as usize);
            let keep = if r.kind.as_deref() != Some("validation") {
                step <= state.step
            } else {
                // A validation ran where the state stands (at an epoch's end or where the
                // budget stopped the run) when it names the state's step and epoch; one after
                // the checkpoint will run again. A kept one counts for the best mIoU even if
                // the process ended before the checkpoint that followed it was written.
                let epoch = r.epoch.map_or(usize::MAX, |e| e as usize);
                let kept = step < state.step || (step == state.step && epoch == state.epoch);
                if let Some(v) = r.miou.filter(|v| kept && v.is_finite() && v.abs() <= 1.0) {
                    state.best_miou = state.best_miou.max(v);
                }
                kept
            };
            if keep {
                let text = line.strip_suffix(b"\n").unwrap_or(&line);
                out.write_all(text).map_err(io(&m))?;
                out.write_all(b"\n").map_err(io(&m))?;
            }
        }
        out.commit().map_err(io(&m))?;
        Ok(state)
    }
}

/// What resuming reads of a `metrics.jsonl` line (the other fields are skipped unparsed).
#[derive(Deserialize)]
struct Record {
    step: Option<u64>,
    epoch: Option<u64>,
    kind: Option<String>,
    miou: Option<f64>,
}

/// Reads the next line of `r` into `line` (with its newline): `None` at the end, `Some(false)`
/// for a line longer than `max` bytes (skipped, `line` holds its start).
fn next_line(
    r: &mut impl BufRead,
    line: &mut Vec<u8>,
    max: usize,
) -> std::io::Result<Option<bool>> {
    line.clear();
    let n = r.by_ref().take(max as u64 + 1).read_until(b'\n', line)?;
    if n == 0 {
        return Ok(None);
    }
    if line.ends_with(b"\n") || n <= max {
        return Ok(Some(true));
    }
    loop {
        let buf = r.fill_buf()?;
        if buf.is_empty() {
            break;
        }
        match buf.iter().position(|&b| b == b'\n') {
            Some(i) => {
                r.consume(i + 1);
                break;
            }
            None => {
                let n = buf.len();
                r.consume(n);
            }
        }
    }
    Ok(Some(false))
}

/// Whether `name` is a temporary sibling of `file` made by our atomic writes:
/// `.FILE.XXXXXX`, six letters or digits.
fn is_temporary_of(name: &str, file: &str) -> bool {
    name.strip_prefix('.')
        .and_then(|r| r.strip_prefix(file))
        .and_then(|r| r.strip_prefix('.'))
        .is_some_and(|s| s.len() == 6 && s.bytes().all(|b| b.is_ascii_alphanumeric()))
}

/// Whether the open `file` is the one `path` names now.
fn same_file(file: &std::fs::File, path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (file.metadata(), std::fs::metadata(path)) {
            (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    {
        let _ = (file, path);
        true
    }
}

/// Refuses a state (read from `path`) past the end of an epoch of `batches` batches.
pub(crate) fn check_position(state: &RunState, batches: usize, path: &Path) -> Result<()> {
    if state.batch_in_epoch > batches {
        return Err(TrainError::Invalid(format!(
            "{}: batch {} of an epoch of {batches} batches",
            path.display(),
            state.batch_in_epoch,
        )));
    }
    Ok(())
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError {
    let p = path.display().to_string();
    move |source| TrainError::Io { path: p, source }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_lines_are_skipped_whole() {
        let text = b"ab\ncdefgh\nij";
        let mut r = BufReader::with_capacity(2, &text[..]);
        let mut line = Vec::new();
        let mut got = Vec::new();
        while let Some(fits) = next_line(&mut r, &mut line, 4).unwrap() {
            got.push((fits, String::from_utf8(line.clone()).unwrap()));
        }
        assert_eq!(
            got,
            [
                (true, "ab\n".to_string()),
                (false, "cdefg".to_string()),
                (true, "ij".to_string())
            ]
        );
    }

    #[test]
    fn temporaries_are_told_by_their_whole_name() {
        assert!(is_temporary_of(
            ".last.safetensors.aB3xYz",
            "last.safetensors"
        ));
        for name in [
            "last.safetensors",
            ".last.safetensors.aB3xY",
            ".last.safetensors.aB3xYz1",
            ".last.safetensors.aB-xYz",
            ".best.safetensors.aB3xYz",
        ] {
            assert!(!is_temporary_of(name, "last.safetensors"), "{name}");
        }
    }

    #[test]
    fn run_states_out_of_range_are_refused() {
        let ok = r#"{"step":3,"epoch":1,"batch_in_epoch":1,"best_miou":0.5,"train_seconds":2.0}"#;
        assert_eq!(RunState::parse(ok).map(|s| s.step), Some(3));
        for bad in [
            ok.replace("\"step\":3", "\"step\":4294967296"),
            ok.replace("\"step\":3", "\"step\":-1"),
            ok.replace("0.5", "1.5"),
            ok.replace("2.0", "-2.0"),
            ok.replace("\"epoch\":1,", ""),
            format!("{ok:width$}", width = MAX_STATE_BYTES + 1),
        ] {
            assert_eq!(RunState::parse(&bad), None, "{bad:.80}");
        }
    }
}
