//! The `monoscene` command line: train, eval, predict, submit, convert, preprocess, export,
//! demo.
//! Thin: it parses, reports progress and calls the libraries.

#![warn(missing_docs)]

mod charts;
mod common;
mod convert;
mod curves;
mod demo;
mod eval;
#[cfg(feature = "onnx")]
mod export;
mod inputs;
mod interrupt;
mod output;
mod predict;
mod preprocess;
mod submit;
mod train;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// MonoScene: monocular 3D semantic scene completion.
#[derive(Parser)]
#[command(name = "monoscene", version, about, propagate_version = true)]
struct Cli {
    /// No progress bars or informational output.
    #[arg(long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Predict the voxel grids of images (labels .npy, rendering .png, point cloud .ply, 3D view
    /// .html).
    // A negative number is a value (`--intrinsics -500,...` gets the camera's message).
    #[command(allow_negative_numbers = true)]
    Predict(predict::Args),
    /// Evaluate a checkpoint on a dataset split (SC / SSC metrics).
    #[command(allow_negative_numbers = true)]
    Eval(eval::Args),
    /// Train on a dataset (validates every epoch, resumable).
    // A negative number is a value (`--lr -1` gets the range's message, not clap's).
    #[command(allow_negative_numbers = true)]
    Train(Box<train::Args>),
    /// Convert an official Lightning checkpoint to safetensors (config in the metadata).
    Convert(convert::Args),
    #[cfg(feature = "onnx")]
    /// Export the network to ONNX (verified against onnxruntime in the tests).
    #[command(allow_negative_numbers = true)]
    Export(export::Args),
    /// Cache the downsampled labels of a dataset.
    Preprocess(preprocess::Args),
    /// Predict the SemanticKITTI frames the completion benchmark scores, as its server takes
    /// them (`sequences/NN/predictions/*.label`, `--zip`).
    #[command(allow_negative_numbers = true)]
    Submit(submit::Args),
    /// Train a small model on generated rooms for a few minutes and compare it with baselines.
    #[command(allow_negative_numbers = true)]
    Demo(demo::Args),
}

/// The global allocator: mimalloc, with the purge policy of [`purge_delay_ms`].
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// How long (ms) mimalloc keeps freed memory before returning it to the kernel
/// (`mi_option_purge_delay`, 15 in mimalloc.h v2), by command.
/// * Inference never returns it (-1): the forward allocates and frees the same large buffers
///   layer after layer, and fresh pages cost a page fault each (a sixth of a NYUv2 forward).
/// * Training returns what lies unused for a second: a step keeps activations for minutes
///   and the backward's recomputed regions free gigabytes in sizes the next ones do not ask
///   for, so memory kept past that is only the peak (the full NYUv2 step: 10.4 GiB kept,
///   7.9 GiB with a one-second purge, no slower: Zen 3); reuse within a layer is quicker.
///   The demo's small model keeps the inference policy.
fn purge_delay_ms(command: &Command) -> i64 {
    match command {
        Command::Train(_) => 1000,
        _ => -1,
    }
}

fn set_purge_delay(ms: i64) {
    const MI_OPTION_PURGE_DELAY: i32 = 15;
    // SAFETY: sets an integer option of the allocator; valid at any time.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, ms as _) }
}

/// Keeps library backtraces out of the one-line error messages: candle captures one into its
/// errors whenever `RUST_BACKTRACE` is set, unless `RUST_LIB_BACKTRACE` says otherwise. Panics
/// keep theirs.
fn no_library_backtraces() {
    if std::env::var_os("RUST_LIB_BACKTRACE").is_none() {
        // Set before any thread starts.
        std::env::set_var("RUST_LIB_BACKTRACE", "0");
    }
}

/// Whether `command` trains, and so has candle's pool park its workers after each op
/// ([`monoscene::train::park_candle_workers`]). Inference keeps candle's default: it runs few
/// such ops and measured no faster with them parked.
fn trains(command: &Command) -> bool {
    matches!(command, Command::Train(_) | Command::Demo(_))
}

fn main() -> ExitCode {
    no_library_backtraces();
    let cli = Cli::parse();
    set_purge_delay(purge_delay_ms(&cli.command));
    if trains(&cli.command) {
        monoscene::train::park_candle_workers();
    }
    interrupt::install();
    let ui = common::Ui { quiet: cli.quiet };
    // A forced kernel path the CPU cannot run is refused before any work.
    if let Err(e) = monoscene::model::ops::Isa::from_env() {
        eprintln!("error: {e}");
        return ExitCode::from(2);
    }
    // On a thread of the compute pool: its serial parts then share the cores with the
    // pool's other workers instead of running beside all of them.
    let result = monoscene::model::ops::on_compute_pool(|| match cli.command {
        Command::Predict(a) => predict::run(a, &ui),
        Command::Eval(a) => eval::run(a, &ui),
        Command::Train(a) => train::run(*a, &ui),
        Command::Convert(a) => convert::run(a, &ui),
        #[cfg(feature = "onnx")]
        Command::Export(a) => export::run(a, &ui),
        Command::Preprocess(a) => preprocess::run(a, &ui),
        Command::Submit(a) => submit::run(a, &ui),
        Command::Demo(a) => demo::run(a, &ui),
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", common::one_line(&e));
            ExitCode::from(2)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::Parser;
    use std::path::Path;

    /// The command lines of a page: its lines indented as code that run `monoscene` (after
    /// any `VAR=value` words, or under an MPI launcher) or the CLI through cargo, a trailing
    /// `\` joining the next line and a `#` comment cut.
    fn command_lines(page: &str) -> Vec<Vec<String>> {
        let mut out = Vec::new();
        let mut pending = String::new();
        for line in page.lines() {
            let Some(code) = line.strip_prefix("    ") else {
                pending.clear();
                continue;
            };
            pending.push_str(code.split(" #").next().unwrap_or(""));
            if let Some(head) = pending.strip_suffix('\\') {
                pending = head.to_string();
                continue;
            }
            let words: Vec<String> = std::mem::take(&mut pending)
                .split_whitespace()
                .skip_while(|w| w.contains('=') && !w.starts_with('-'))
                .map(|w| w.trim_matches(|c| c == '"' || c == '\'').to_string())
                .collect();
            let args = match words.first().map(String::as_str) {
                Some("monoscene") => words[1..].to_vec(),
                Some("mpirun" | "mpiexec" | "srun") => {
                    match words.iter().position(|w| w == "monoscene") {
                        Some(i) => words[i + 1..].to_vec(),
                        None => continue,
                    }
                }
                Some("cargo") if words.get(1).is_some_and(|w| w == "run") => {
                    match words.iter().position(|w| w == "--") {
                        Some(i) if words.join(" ").contains("-p monoscene-cli") => {
                            words[i + 1..].to_vec()
                        }
                        _ => continue,
                    }
                }
                _ => continue,
            };
            out.push(args);
        }
        out
    }

    /// Every command line the README and the guides show parses with the current CLI, and
    /// the README stays a front page.
    #[test]
    fn every_command_line_in_the_docs_parses() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut pages = vec![root.join("README.md")];
        let mut docs: Vec<_> = std::fs::read_dir(root.join("docs"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "md"))
            .collect();
        docs.sort();
        pages.extend(docs);
        let mut total = 0;
        for page in &pages {
            let text = std::fs::read_to_string(page).unwrap();
            for args in command_lines(&text) {
                let line = args.join(" ");
                if let Err(e) = Cli::try_parse_from(std::iter::once("monoscene".into()).chain(args))
                {
                    // `--help` and `--version` end the parse as errors of their own kind.
                    use clap::error::ErrorKind::{DisplayHelp, DisplayVersion};
                    assert!(
                        matches!(e.kind(), DisplayHelp | DisplayVersion),
                        "{}: `monoscene {line}` does not parse: {e}",
                        page.display()
                    );
                }
                total += 1;
            }
        }
        assert!(total >= 10, "only {total} command lines found in {pages:?}");
        let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
        let n = readme.lines().count();
        assert!(
            n < 200,
            "README.md has {n} lines: a front page has fewer than 200"
        );
    }

    #[test]
    fn command_lines_are_found_joined_and_cut() {
        let page = "text monoscene x\n    MONOSCENE_ISA=avx2 monoscene predict \\\n    --out o  # a comment\n\n    cargo run --release -p monoscene-cli -- demo\n    cargo test -p monoscene-cli -- --ignored\n    mpirun -np 2 --hostfile h monoscene train --out r\n";
        assert_eq!(
            command_lines(page),
            [
                vec!["predict", "--out", "o"],
                vec!["demo"],
                vec!["train", "--out", "r"]
            ]
        );
    }
}
