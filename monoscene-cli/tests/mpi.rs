//! `mpirun -np 2 monoscene train` (a build with the `mpi` feature) on generated rooms: the
//! steps of one process with the same global batch, to the bit; a killed rank ending the job
//! within a bounded time, and `--resume` continuing from the last checkpoint as an
//! uninterrupted run.
//! Skips, loudly, where no `mpirun` is installed (CI installs Open MPI).
#![cfg(feature = "mpi")]

mod common;
use common::*;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn mpirun() -> Option<Command> {
    let found = Command::new("mpirun")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !found {
        eprintln!("SKIPPED: no mpirun (Debian: apt-get install openmpi-bin libopenmpi-dev)");
        return None;
    }
    let mut c = Command::new("mpirun");
    // Two ranks on a machine of two cores, as root in CI.
    c.args(["-np", "2", "--oversubscribe"]);
    if is_root() {
        c.arg("--allow-run-as-root");
    }
    c.arg(env!("CARGO_BIN_EXE_monoscene"));
    Some(c)
}

fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status").is_ok_and(|s| {
        s.lines()
            .find(|l| l.starts_with("Uid:"))
            .is_some_and(|l| l.split_whitespace().nth(1) == Some("0"))
    })
}

/// The flags of a small run of `steps` steps of the global batch 2 into `out`.
fn train_args(data: &Path, out: &Path, steps: usize) -> Vec<String> {
    let mut v: Vec<String> = [
        "--quiet",
        "train",
        "--preset",
        "nyu",
        "--backbone",
        "b0",
        "--feature",
        "16",
        "--downscale",
        "8",
        "--batch-size",
        "2",
        "--lr",
        "1e-4",
        "--checkpoint-every",
        "1",
        "--max-val-scenes",
        "2",
        "--epochs",
        "1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    v.extend([
        "--max-steps".into(),
        steps.to_string(),
        "--data-root".into(),
        data.display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ]);
    v
}

fn losses(run: &Path) -> Vec<f64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["loss"].as_f64())
        .collect()
}

fn data(dir: &Path) -> PathBuf {
    let root = dir.join("rooms");
    monoscene::data::synthetic::write_split(&root, "train", 8, 31).unwrap();
    monoscene::data::synthetic::write_split(&root, "test", 2, 32).unwrap();
    root
}

/// Every tensor of the checkpoint in `run` (weights, batch-norm statistics, optimizer
/// moments), by name, as its bytes.
fn checkpoint(run: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(run.join("checkpoint.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut all: Vec<(String, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(k, t)| (k, t.data().to_vec()))
        .collect();
    all.sort();
    all
}

/// Two ranks of one scene each train as one process with their batch of two, to the bit: the
/// losses of every step and every tensor of the last checkpoint.
#[test]
fn two_mpi_ranks_train_as_one_process() {
    let Some(mut mpi) = mpirun() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let root = data(tmp.path());
    let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
    assert_success(&bin().args(train_args(&root, &one, 3)).output().unwrap());
    let st = mpi.args(train_args(&root, &two, 3)).output().unwrap();
    assert_success(&st);
    let (a, b) = (losses(&one), losses(&two));
    assert_eq!(a.len(), 3, "{a:?}");
    assert_eq!(a, b, "the losses of one process and of two ranks");
    let (x, y) = (checkpoint(&one), checkpoint(&two));
    assert!(x.iter().any(|(k, _)| k.ends_with("running_mean")));
    assert!(x.iter().any(|(k, _)| k.starts_with("optimizer.")));
    assert_eq!(x.len(), y.len());
    for ((k, p), (l, q)) in x.iter().zip(&y) {
        assert_eq!(k, l);
        assert!(p == q, "{k} differs between one process and two ranks");
    }
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(two.join("train.json")).unwrap()).unwrap();
    assert_eq!(state["batch_size"], 2);
}

/// A rank killed mid-run ends the job (the launcher stops the other) within 60 s; the last
/// complete checkpoint stays, and `--resume` on two ranks ends where an uninterrupted run
/// does, loss for loss. Resuming on one process is refused.
#[test]
fn a_killed_rank_ends_the_job_and_the_run_resumes() {
    let Some(mut uninterrupted) = mpirun() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let root = data(tmp.path());
    let (whole, killed) = (tmp.path().join("whole"), tmp.path().join("killed"));
    let steps = 4;
    let st = uninterrupted
        .args(train_args(&root, &whole, steps))
        .output()
        .unwrap();
    assert_success(&st);

    let mut job = mpirun()
        .unwrap()
        .args(train_args(&root, &killed, steps))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Once a checkpoint is written, kill rank 1.
    let start = Instant::now();
    while !killed.join("checkpoint.safetensors").exists() {
        assert!(start.elapsed() < Duration::from_secs(300), "no checkpoint");
        std::thread::sleep(Duration::from_millis(100));
    }
    let rank1 = rank_pid(1, &killed).expect("rank 1's process");
    let t = Instant::now();
    let _ = Command::new("kill")
        .args(["-9", &rank1.to_string()])
        .status();
    let status = loop {
        if let Some(s) = job.try_wait().unwrap() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the job outlived its killed rank"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(!status.success());
    let done = losses(&killed).len();
    assert!(done >= 1 && done < steps, "{done} steps before the kill");

    let resume = |c: &mut Command| {
        c.args(["--quiet", "train", "--resume"])
            .arg(&killed)
            .output()
            .unwrap()
    };
    assert_one_line_error(&resume(&mut bin()), "resume it on as many");
    assert_success(&resume(&mut mpirun().unwrap()));
    assert_eq!(losses(&killed), losses(&whole));
}

/// The pid of rank `rank` (its `OMPI_COMM_WORLD_RANK`) of our binary training into `out`.
fn rank_pid(rank: usize, out: &Path) -> Option<u32> {
    let exe = std::fs::canonicalize(env!("CARGO_BIN_EXE_monoscene")).ok()?;
    for e in std::fs::read_dir("/proc").ok()? {
        let Ok(e) = e else { continue };
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let p = e.path();
        if std::fs::read_link(p.join("exe")).ok().as_ref() != Some(&exe) {
            continue;
        }
        let cmdline = std::fs::read(p.join("cmdline")).unwrap_or_default();
        let out = out.display().to_string();
        if !cmdline.split(|&b| b == 0).any(|a| a == out.as_bytes()) {
            continue;
        }
        let env = std::fs::read(p.join("environ")).unwrap_or_default();
        let want = format!("OMPI_COMM_WORLD_RANK={rank}");
        if env.split(|&b| b == 0).any(|kv| kv == want.as_bytes()) {
            return Some(pid);
        }
    }
    None
}
