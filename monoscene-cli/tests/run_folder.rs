//! A training run folder under what loses users' work: SIGKILL at any instant (also inside a
//! checkpoint's write), a full disk, a second process on the same folder, a run killed before
//! its first checkpoint, a log line of 100 MB. After each, the folder holds one consistent
//! checkpoint and nothing else of ours, and `--resume` continues step for step.

mod common;

use common::*;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The files a run folder may hold between two processes (a killed holder leaves its lock
/// file, which holds nothing once the process is gone).
const RUN_FILES: [&str; 7] = [
    "best.safetensors",
    "checkpoint.safetensors",
    "curves.png",
    "last.safetensors",
    "metrics.jsonl",
    "train.json",
    "train.lock",
];

/// Two synthetic training rooms and one to validate on.
fn rooms(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    monoscene::data::synthetic::write_split(&data, "train", 2, 5).unwrap();
    monoscene::data::synthetic::write_split(&data, "test", 1, 6).unwrap();
    data
}

/// A new run of `steps` steps into `run`, checkpointed after every step.
fn new_run(data: &Path, run: &Path, steps: usize) -> Command {
    let mut c = bin();
    c.args(["--quiet", "train", "--preset", "nyu", "--backbone", "b0"])
        .args(["--feature", "8", "--lr", "2e-3", "--downscale", "4"])
        .args(["--checkpoint-every", "1", "--max-val-scenes", "1"])
        .args(["--epochs", "50", "--max-steps", &steps.to_string()])
        .arg("--data-root")
        .arg(data)
        .arg("--out")
        .arg(run);
    c
}

/// `--resume run` up to `steps` steps.
fn resume(run: &Path, steps: usize) -> Command {
    let mut c = bin();
    c.args([
        "--quiet",
        "train",
        "--max-steps",
        &steps.to_string(),
        "--resume",
    ])
    .arg(run);
    c
}

fn quiet(mut c: Command) -> Child {
    c.stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The size of the largest file the process `pid` has open in `dir` that is not yet in
/// place (an unnamed temporary, `(deleted)`, or a dotted sibling): `None` when it writes none.
fn writing_into(pid: u32, dir: &Path) -> Option<u64> {
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?;
    let dir = dir.to_string_lossy().to_string();
    fds.flatten()
        .filter(|fd| {
            std::fs::read_link(fd.path()).is_ok_and(|target| {
                let t = target.to_string_lossy();
                let name = t.get(dir.len()..).unwrap_or("").trim_start_matches('/');
                t.starts_with(&dir) && (t.ends_with("(deleted)") || name.starts_with('.'))
            })
        })
        .filter_map(|fd| std::fs::metadata(fd.path()).ok().map(|m| m.len()))
        .max()
}

/// The folder holds run files only, and its checkpoint (if any) is whole: a run state, and
/// an optimizer whose step count is that state's.
fn assert_consistent(run: &Path, context: &str) {
    let mut temporaries = Vec::new();
    for e in std::fs::read_dir(run).unwrap() {
        let name = e.unwrap().file_name().into_string().unwrap();
        if !RUN_FILES.contains(&name.as_str()) {
            temporaries.push(name);
        }
    }
    // A write's file is unnamed until its commit links it beside its name and renames it over
    // the old one: a kill between those two calls leaves that one, which the next start removes.
    assert!(
        temporaries.is_empty() || (context.starts_with("after kill") && temporaries.len() == 1),
        "{context}: {temporaries:?} left in the run folder"
    );
    if let Some(t) = temporaries.first() {
        let ours = RUN_FILES.iter().any(|f| {
            t.strip_prefix(&format!(".{f}."))
                .is_some_and(|r| r.len() == 6 && r.bytes().all(|b| b.is_ascii_alphanumeric()))
        });
        assert!(ours, "{context}: {t} in the run folder");
    }
    let ck = run.join("checkpoint.safetensors");
    if !ck.exists() {
        return;
    }
    let bytes = std::fs::read(&ck).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .unwrap_or_else(|e| panic!("{context}: the checkpoint does not read: {e}"));
    let state = run_state(run);
    // A parameter without a gradient (a branch the losses do not reach) is not stepped.
    let steps = st
        .names()
        .into_iter()
        .filter(|k| k.starts_with("optimizer.") && k.ends_with(".step"))
        .map(|k| i64::from_le_bytes(st.tensor(k).unwrap().data().try_into().unwrap()))
        .max()
        .expect("the optimizer's step counts");
    assert_eq!(
        steps as u64,
        state["step"].as_u64().unwrap(),
        "{context}: the optimizer's steps and the run state's"
    );
}

/// Losses equal to 1e-6 relative, step for step.
fn assert_same_losses(got: &[(u64, f64)], want: &[(u64, f64)]) {
    assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
    for (g, w) in got.iter().zip(want) {
        assert_eq!(g.0, w.0, "{got:?} vs {want:?}");
        assert!((g.1 - w.1).abs() <= 1e-6 * w.1.abs(), "{got:?} vs {want:?}");
    }
}

/// A small generator of kill instants (xorshift), seeded from the clock and printed, so that
/// a failing sequence can be replayed with `MONOSCENE_KILL_SEED`.
struct Instants(u64);

impl Instants {
    fn next(&mut self, below: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 % below.max(1)
    }
}

#[cfg(target_os = "linux")]
#[test]
fn sigkill_at_any_instant_resumes_step_for_step() {
    const STEPS: usize = 8;
    const KILLS: usize = 24;
    let tmp = tempfile::tempdir().unwrap();
    let data = rooms(tmp.path());
    let a = tmp.path().join("a");
    // Timed: how long a start takes to its first step's record, and a step.
    let t0 = Instant::now();
    let mut child = quiet(new_run(&data, &a, STEPS));
    let mut first_ms = None;
    while child.try_wait().unwrap().is_none() {
        if first_ms.is_none()
            && std::fs::metadata(a.join("metrics.jsonl")).is_ok_and(|m| m.len() > 0)
        {
            first_ms = Some(t0.elapsed().as_millis() as u64);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_success(&child.wait_with_output().unwrap());
    let whole_ms = t0.elapsed().as_millis() as u64;
    let first_ms = first_ms.unwrap_or(whole_ms);
    let step_ms = (whole_ms - first_ms) / (STEPS as u64 - 1);
    eprintln!("uninterrupted: {whole_ms} ms, the first step's record at {first_ms} ms, {step_ms} ms a step");
    let want = step_losses(&a);
    assert_eq!(want.len(), STEPS);

    let seed = std::env::var("MONOSCENE_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
                | 1
        });
    eprintln!("kill instants from MONOSCENE_KILL_SEED={seed}");
    let mut at = Instants(seed);
    let b = tmp.path().join("b");
    let weights_bytes = std::fs::metadata(a.join("last.safetensors")).unwrap().len();
    let (mut kills, mut in_writes, mut in_checkpoints, mut new_starts) = (0, 0, 0, 0);
    for attempt in 0.. {
        assert!(attempt < 200, "the run did not end after {attempt} starts");
        // Before the first checkpoint the same command starts the run again; after it,
        // --resume continues it (and also before it, from step 0, once train.json is there).
        let cmd = if !b.join("checkpoint.safetensors").exists()
            && (!b.join("train.json").exists() || attempt % 2 == 0)
        {
            new_starts += 1;
            new_run(&data, &b, STEPS)
        } else {
            resume(&b, STEPS)
        };
        let mut child = quiet(cmd);
        if kills < KILLS {
            let t = Instant::now();
            // Every other kill strikes inside a write into the folder: one in two of those
            // inside the checkpoint's (a temporary grown past the weights' size), the others
            // inside the k-th file written (settings, log, weights or checkpoint).
            let in_write = kills % 2 == 1;
            let in_checkpoint = kills % 4 == 3;
            // With one step left, only the start is struck, so that the run lasts the kills.
            let last_step = b.join("checkpoint.safetensors").exists()
                && run_state(&b)["step"].as_u64() == Some(STEPS as u64 - 1);
            let (limit, mut writes_left) = match (in_write, last_step) {
                (_, true) => (at.next(first_ms / 2), 0),
                (true, false) => (whole_ms, 1 + at.next(4)),
                (false, false) => (at.next(first_ms + step_ms / 2), 0),
            };
            let (mut seen, mut was_writing) = (None, false);
            while t.elapsed() < Duration::from_millis(limit) && child.try_wait().unwrap().is_none()
            {
                let size = match in_write && !last_step {
                    true => writing_into(child.id(), &b),
                    false => None,
                };
                let strike = match in_checkpoint {
                    true => size.is_some_and(|n| n > weights_bytes),
                    false => {
                        let starts = size.is_some() && !was_writing;
                        writes_left -= starts as u64;
                        starts && writes_left == 0
                    }
                };
                if strike {
                    std::thread::sleep(Duration::from_micros(at.next(3000)));
                    seen = writing_into(child.id(), &b);
                    break;
                }
                was_writing = size.is_some();
                std::thread::sleep(Duration::from_micros(200));
            }
            if child.try_wait().unwrap().is_none() {
                child.kill().unwrap();
                kills += 1;
                in_writes += seen.is_some() as usize;
                // Larger than the weights alone: the checkpoint's own write.
                in_checkpoints += seen.is_some_and(|n| n > weights_bytes) as usize;
                let _ = child.wait();
                assert_consistent(&b, &format!("after kill {kills}"));
                continue;
            }
        }
        let out = child.wait_with_output().unwrap();
        assert_success(&out);
        if run_state(&b)["step"].as_u64() == Some(STEPS as u64) {
            break;
        }
    }
    eprintln!(
        "{kills} kills, {in_writes} inside a write ({in_checkpoints} inside a checkpoint's), \
         {new_starts} new starts"
    );
    assert!(kills >= 20, "only {kills} kills before the run ended");
    assert!(in_writes >= 5, "only {in_writes} kills inside a write");
    assert!(in_checkpoints >= 1, "no kill inside a checkpoint's write");
    assert_consistent(&b, "at the end");
    assert_same_losses(&step_losses(&b), &want);
}

/// A run killed before its first checkpoint is started again by the same command, or
/// resumed from step 0; never a folder both refuse.
#[test]
fn a_run_killed_before_its_first_checkpoint_starts_again() {
    let tmp = tempfile::tempdir().unwrap();
    let data = rooms(tmp.path());
    let a = tmp.path().join("a");
    assert_success(&new_run(&data, &a, 2).output().unwrap());
    let want = step_losses(&a);
    for how in ["again", "resume"] {
        let run = tmp.path().join(how);
        // What such a process leaves: its settings, a log of a step not checkpointed, weights
        // of a validation, and the temporary file of a write it was in.
        assert_success(&new_run(&data, &run, 2).output().unwrap());
        std::fs::remove_file(run.join("checkpoint.safetensors")).unwrap();
        std::fs::write(run.join(".checkpoint.safetensors.Ab12Cd"), b"half").unwrap();
        let st = match how {
            "again" => new_run(&data, &run, 2).output().unwrap(),
            _ => resume(&run, 2).output().unwrap(),
        };
        assert_success(&st);
        assert_consistent(&run, how);
        assert_same_losses(&step_losses(&run), &want);
    }
}

/// The folder belongs to one process: a second `train` or `--resume` on it is refused,
/// naming the first, and the first runs on untouched.
#[cfg(target_os = "linux")]
#[test]
fn a_second_process_on_a_run_folder_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let data = rooms(tmp.path());
    let a = tmp.path().join("a");
    assert_success(&new_run(&data, &a, 4).output().unwrap());
    let run = tmp.path().join("run");
    let mut first = new_run(&data, &run, 4);
    let first = first
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while !run.join("train.json").exists() {
        assert!(t.elapsed().as_secs() < 300, "the first run never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    for second in [new_run(&data, &run, 4), resume(&run, 4)] {
        let st = { second }.output().unwrap();
        assert_one_line_error(&st, &format!("in use by process {}", first.id()));
    }
    assert_success(&first.wait_with_output().unwrap());
    assert_consistent(&run, "after both");
    assert_same_losses(&step_losses(&run), &step_losses(&a));
    assert!(
        !run.join("train.lock").exists(),
        "the lock goes with its process"
    );
}

/// `--resume` reads what it needs of each log line within a bound: a line of 100 MB costs no
/// memory beyond a normal resume's, and is dropped.
#[test]
fn a_huge_log_line_is_skipped_within_a_bound() {
    let tmp = tempfile::tempdir().unwrap();
    let data = rooms(tmp.path());
    let peak_of_resume = |run: &Path, junk: bool| {
        assert_success(&new_run(&data, run, 1).output().unwrap());
        if junk {
            use std::io::Write;
            let mut f = std::fs::OpenOptions::new()
                .append(true)
                .open(run.join("metrics.jsonl"))
                .unwrap();
            let line = format!("{{\"step\":1,\"x\":[{}0]}}\n", "0,".repeat(50 << 20));
            f.write_all(line.as_bytes()).unwrap();
        }
        assert_success(&resume(run, 2).output().unwrap());
        let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        assert!(log.len() < 1 << 20, "{} bytes of log", log.len());
        let last: serde_json::Value = log
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .rfind(|v| v["step"] == 2 && v.get("kind").is_none())
            .unwrap();
        last["peak_rss_mb"].as_f64().unwrap()
    };
    let normal = peak_of_resume(&tmp.path().join("normal"), false);
    let junk = peak_of_resume(&tmp.path().join("junk"), true);
    assert!(
        junk < normal + 64.0,
        "peak {junk} MiB, {normal} MiB without the line"
    );
}

/// A tmpfs mounted for the test (root only), unmounted when dropped.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, bytes: u64) -> Option<Self> {
        std::fs::create_dir_all(dir).ok()?;
        let st = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir)
            .stderr(Stdio::null())
            .status()
            .ok()?;
        st.success().then(|| Self(dir.to_path_buf()))
    }

    fn resize(&self, bytes: u64) {
        let st = Command::new("mount")
            .args(["-o", &format!("remount,size={bytes}")])
            .arg(&self.0)
            .status()
            .unwrap();
        assert!(st.success());
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// The space `dir`'s files take on a tmpfs (whole pages).
fn used(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len().div_ceil(4096) * 4096)
        .sum()
}

/// A disk that fills during a checkpoint's write: exit 2 with one line, the previous
/// checkpoint intact, and resumable once there is space.
#[cfg(target_os = "linux")]
#[test]
fn a_full_disk_keeps_the_previous_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let data = rooms(tmp.path());
    let a = tmp.path().join("a");
    assert_success(&new_run(&data, &a, 2).output().unwrap());
    let Some(disk) = Tmpfs::mount(&tmp.path().join("disk"), 1 << 30) else {
        eprintln!(
            "SKIPPED a_full_disk_keeps_the_previous_checkpoint: no tmpfs can be mounted here \
             (it needs root); the full-disk case is not tested on this machine"
        );
        return;
    };
    let run = disk.0.join("run");
    assert_success(&new_run(&data, &run, 1).output().unwrap());
    let before = std::fs::read(run.join("checkpoint.safetensors")).unwrap();
    // Room for the log and half a checkpoint more: the next checkpoint cannot be written.
    disk.resize(used(&run) + before.len() as u64 / 2 + (64 << 10));
    let st = resume(&run, 2).output().unwrap();
    assert_one_line_error(&st, "checkpoint.safetensors");
    assert_consistent(&run, "after the full disk");
    assert_eq!(
        std::fs::read(run.join("checkpoint.safetensors")).unwrap(),
        before
    );
    disk.resize(1 << 30);
    assert_success(&resume(&run, 2).output().unwrap());
    assert_consistent(&run, "resumed");
    assert_same_losses(&step_losses(&run), &step_losses(&a));
}
