//! Training progress: a progress bar over steps, and after each validation `curves.png`
//! (loss terms and validation IoU / mIoU over steps) redrawn in the run folder.

use crate::charts;
use crate::common::Ui;
use crate::output::save_png;
use indicatif::ProgressBar;
use monoscene::fit::{Observer, RunState};
use monoscene::losses::{Scope, SscMetrics};
use monoscene::model::recompute::Saved;
use monoscene::train::{StepLosses, Trainer};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Blocks named one by one in `--memory-report` (the rest in one sum).
const MEMORY_REPORT_LINES: usize = 15;

/// Observer of a training run.
pub struct Curves {
    dir: PathBuf,
    bar: ProgressBar,
    losses: BTreeMap<String, Vec<(usize, f64)>>,
    val: Vec<(usize, f64, f64)>,
    /// Where no terminal shows the bar (a log file, a CI job): a line now and then instead,
    /// and when the next one is due.
    log: Option<std::time::Instant>,
    total: Option<usize>,
}

/// Seconds between the progress lines written where no terminal shows the bar.
const LOG_SECONDS: u64 = 30;

impl Curves {
    /// Observes a run writing into `dir`; `total` steps for the bar when known.
    pub fn new(dir: PathBuf, ui: &Ui, total: Option<usize>) -> Self {
        let bar = match total {
            Some(n) => ui.bar(n, "train"),
            None if ui.quiet => ProgressBar::hidden(),
            None => ProgressBar::new_spinner(),
        };
        use std::io::IsTerminal;
        let log = (!ui.quiet && !std::io::stderr().is_terminal()).then(std::time::Instant::now);
        Self {
            dir,
            bar,
            losses: BTreeMap::new(),
            val: Vec::new(),
            log,
            total,
        }
    }

    /// The progress bar (a handle: ending it ends this one).
    pub fn bar(&self) -> ProgressBar {
        self.bar.clone()
    }
}

impl Observer for Curves {
    fn step(&mut self, s: &RunState, lr: f64, l: &StepLosses) {
        self.bar.set_position(s.step as u64);
        let peak = monoscene::fit::peak_memory()
            .map(|b| format!(" peak {:.1} GiB", b as f64 / (1u64 << 30) as f64))
            .unwrap_or_default();
        let line = format!("epoch {} loss {:.4} lr {lr:.1e}{peak}", s.epoch, l.total);
        let now = std::time::Instant::now();
        if self.log.is_some_and(|due| now >= due) {
            let of = self.total.map(|n| format!("/{n}")).unwrap_or_default();
            eprintln!("step {}{of} {line}", s.step);
            self.log = Some(now + std::time::Duration::from_secs(LOG_SECONDS));
        }
        self.bar.set_message(line);
        self.bar.tick();
        self.losses
            .entry("total".into())
            .or_default()
            .push((s.step, l.total));
        for (k, v) in &l.terms {
            self.losses.entry(k.clone()).or_default().push((s.step, *v));
        }
    }

    /// Printed on stdout even with `--quiet`: it was asked for.
    fn memory_report(&mut self, saved: &[Saved]) {
        let gib = |b: u64| b as f64 / (1u64 << 30) as f64;
        let total: u64 = saved.iter().map(|s| s.bytes).sum();
        let mut lines = vec![format!(
            "memory report: the training forward keeps {:.3} GiB for the backward pass in {} \
             blocks without checkpointing (the largest first):",
            gib(total),
            saved.len()
        )];
        for s in saved.iter().take(MEMORY_REPORT_LINES) {
            lines.push(format!("  {:>8.3} GiB  {}", gib(s.bytes), s.name));
        }
        if saved.len() > MEMORY_REPORT_LINES {
            let rest: u64 = saved[MEMORY_REPORT_LINES..].iter().map(|s| s.bytes).sum();
            lines.push(format!(
                "  {:>8.3} GiB  the {} others",
                gib(rest),
                saved.len() - MEMORY_REPORT_LINES
            ));
        }
        self.bar.suspend(|| {
            for l in &lines {
                println!("{l}");
            }
        });
    }

    fn validated(&mut self, s: &RunState, m: &SscMetrics, _t: &Trainer) {
        if let Some(st) = m.stats(Scope::Whole) {
            self.val.push((s.step, st.iou, st.miou));
        }
        let drawn = charts::curves_png(&self.losses, &self.val)
            .and_then(|img| save_png(&img, &self.dir.join("curves.png")));
        if let Err(e) = drawn {
            self.bar
                .println(format!("warning: cannot write curves.png: {e:#}"));
        }
    }
}
