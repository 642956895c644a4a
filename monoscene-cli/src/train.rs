//! `monoscene train`: trains on a dataset split, validating every epoch; `--resume` continues
//! a killed run exactly where its last checkpoint stopped.

use crate::common::{self, Preset, Ui};
use crate::curves::Curves;
use crate::output::{check_not_input, write_atomic, Inputs, OutDir};
use anyhow::{bail, Context, Result};
use monoscene::classes::classes;
use monoscene::config::TrainConfig;
use monoscene::data::loader::LoaderConfig;
use monoscene::dataset::{SampleOptions, SceneDataset};
use monoscene::fit::{fit, FitData, FitOptions, RunDir, RunState, Silent};
use monoscene::model::dist::Collective;
use monoscene::model::weights::WeightFile;
use monoscene::model::Config;
use monoscene::train::Trainer;
use std::path::PathBuf;
use std::sync::Arc;

/// Arguments of `monoscene train` (flags override `--config`; `--resume` reads the run's own).
#[derive(clap::Args, Clone)]
pub struct Args {
    /// Dataset.
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// Dataset root.
    #[arg(long)]
    data_root: Option<PathBuf>,
    /// Preprocess cache folder (filled on first use).
    #[arg(long)]
    preprocess_root: Option<PathBuf>,
    /// Run folder (checkpoints, metrics.jsonl, curves.png).
    #[arg(long)]
    out: Option<PathBuf>,
    /// A TOML file with any of these options (same names, `_` for `-`; see
    /// `monoscene::config::TrainConfig`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue the killed run in this folder.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Batch size (the paper's is 4, batch norm's statistics taken over all 4 scenes).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Batches per optimisation step (gradient accumulation: the mean loss of N batches;
    /// batch norm sees each batch alone).
    #[arg(long)]
    accumulate: Option<usize>,
    /// Activation checkpointing: `off` keeps every activation for the backward pass,
    /// `blocks` (the default) recomputes each stage / level in it, `all` each block (less
    /// memory, more time, the same gradients). May change on --resume.
    #[arg(long)]
    checkpointing: Option<String>,
    /// Before the first step, print what the training forward keeps for the backward pass,
    /// by block (the largest first).
    #[arg(long)]
    memory_report: bool,
    /// Mixed precision: bf16 products with f32 sums in the convolutions of the forward and
    /// backward passes, f32 weights, gradients and optimizer state (on CPUs with AVX512-BF16;
    /// elsewhere it says so and runs f32).
    #[arg(long)]
    bf16: bool,
    /// Learning rate (AdamW).
    #[arg(long)]
    lr: Option<f64>,
    /// Weight decay (AdamW).
    #[arg(long)]
    weight_decay: Option<f64>,
    /// Epochs at which the learning rate is multiplied by 0.1 (comma-separated; default 20,
    /// the reference's).
    #[arg(long, value_delimiter = ',')]
    milestones: Option<Vec<usize>>,
    /// Stop after this many steps.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Initial weights (`.ckpt` / `.safetensors` with the same architecture).
    #[arg(long)]
    init: Option<PathBuf>,
    /// ImageNet weights of the EfficientNet backbone to start from, as the reference does
    /// (geffnet's or timm's `tf_efficientnet_bN_ns` state dict: `.pth` or `.safetensors`).
    #[arg(long)]
    backbone_weights: Option<PathBuf>,
    /// Backbone: b0 .. b7.
    #[arg(long)]
    backbone: Option<String>,
    /// Feature channels.
    #[arg(long)]
    feature: Option<usize>,
    /// Local frustums per image side.
    #[arg(long)]
    frustum_size: Option<usize>,
    /// Image downscaling factor (1 = full resolution).
    #[arg(long)]
    downscale: Option<usize>,
    /// Checkpoint every N steps.
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Validation scenes per epoch.
    #[arg(long)]
    max_val_scenes: Option<usize>,
    /// Without the cross-entropy.
    #[arg(long)]
    no_ce_loss: bool,
    /// Without the semantic SCAL loss.
    #[arg(long)]
    no_sem_scal_loss: bool,
    /// Without the geometric SCAL loss.
    #[arg(long)]
    no_geo_scal_loss: bool,
    /// Without the frustum proportion loss.
    #[arg(long)]
    no_fp_loss: bool,
    /// Without the relation loss.
    #[arg(long)]
    no_relation_loss: bool,
    /// Without the 3D context relation prior (implies --no-relation-loss).
    #[arg(long)]
    no_context_prior: bool,
    /// Where to train (a resumed run may move): not one of the run's settings.
    #[command(flatten)]
    device: common::DeviceArg,
}

/// The flags that set an option of the run (`--config`, `--out` and `--resume` aside), by
/// name, when given.
fn given_flags(a: &Args) -> Vec<&'static str> {
    let flags = [
        ("--preset", a.preset.is_some()),
        ("--data-root", a.data_root.is_some()),
        ("--preprocess-root", a.preprocess_root.is_some()),
        ("--init", a.init.is_some()),
        ("--backbone-weights", a.backbone_weights.is_some()),
        ("--epochs", a.epochs.is_some()),
        ("--batch-size", a.batch_size.is_some()),
        ("--accumulate", a.accumulate.is_some()),
        ("--checkpointing", a.checkpointing.is_some()),
        ("--bf16", a.bf16),
        ("--lr", a.lr.is_some()),
        ("--weight-decay", a.weight_decay.is_some()),
        ("--milestones", a.milestones.is_some()),
        ("--max-steps", a.max_steps.is_some()),
        ("--seed", a.seed.is_some()),
        ("--backbone", a.backbone.is_some()),
        ("--feature", a.feature.is_some()),
        ("--frustum-size", a.frustum_size.is_some()),
        ("--downscale", a.downscale.is_some()),
        ("--checkpoint-every", a.checkpoint_every.is_some()),
        ("--max-val-scenes", a.max_val_scenes.is_some()),
        ("--no-ce-loss", a.no_ce_loss),
        ("--no-sem-scal-loss", a.no_sem_scal_loss),
        ("--no-geo-scal-loss", a.no_geo_scal_loss),
        ("--no-fp-loss", a.no_fp_loss),
        ("--no-relation-loss", a.no_relation_loss),
        ("--no-context-prior", a.no_context_prior),
    ];
    flags.iter().filter(|f| f.1).map(|f| f.0).collect()
}

/// Refuses the flags `--resume` would ignore: a resumed run keeps its settings and may only
/// be given a new budget (`--max-steps`, `--epochs`).
fn check_resume_flags(a: &Args) -> Result<()> {
    let mut given: Vec<&str> = [("--config", a.config.is_some()), ("--out", a.out.is_some())]
        .iter()
        .filter(|g| g.1)
        .map(|g| g.0)
        .collect();
    given.extend(
        given_flags(a)
            .into_iter()
            .filter(|f| !["--max-steps", "--epochs", "--checkpointing"].contains(f)),
    );
    if !given.is_empty() {
        bail!(
            "--resume continues a run with its own settings (RUN/train.json); only --max-steps, \
             --epochs and --checkpointing may change, but {} given",
            given.join(", ")
        );
    }
    Ok(())
}

/// A path made absolute (against the working directory), so that `train.json` still names
/// the same files when the run is resumed from elsewhere.
fn absolute(p: &std::path::Path) -> Result<PathBuf> {
    std::path::absolute(p)
        .with_context(|| format!("{}: cannot make the path absolute", p.display()))
}

/// `--checkpointing`, when given.
fn set_checkpointing(c: &mut TrainConfig, a: &Args) -> Result<()> {
    if let Some(m) = &a.checkpointing {
        c.checkpointing = m
            .parse()
            .map_err(anyhow::Error::msg)
            .context("--checkpointing")?;
    }
    Ok(())
}

/// The settings of a new run: `--config`'s, the flags merged onto them.
fn resolve(a: &Args) -> Result<TrainConfig> {
    for (flag, x) in [("--lr", a.lr), ("--weight-decay", a.weight_decay)] {
        if matches!(x, Some(x) if !x.is_finite()) {
            bail!("{flag} must be a finite number");
        }
    }
    let mut c = match &a.config {
        Some(p) => TrainConfig::from_toml_file(p)?,
        None => TrainConfig::default(),
    };
    // A flag given replaces the file's value.
    fn set<T: Clone>(to: &mut T, flag: &Option<T>) {
        if let Some(v) = flag {
            *to = v.clone();
        }
    }
    fn set_some<T: Clone>(to: &mut Option<T>, flag: &Option<T>) {
        if flag.is_some() {
            *to = flag.clone();
        }
    }
    if let Some(p) = a.preset {
        c.preset = Some(p.into());
    }
    set_some(&mut c.data_root, &a.data_root);
    set_some(&mut c.preprocess_root, &a.preprocess_root);
    set_some(&mut c.init, &a.init);
    set_some(&mut c.backbone_weights, &a.backbone_weights);
    set_some(&mut c.out, &a.out);
    set(&mut c.epochs, &a.epochs);
    set(&mut c.batch_size, &a.batch_size);
    set(&mut c.accumulate, &a.accumulate);
    set(&mut c.lr, &a.lr);
    set(&mut c.weight_decay, &a.weight_decay);
    set(&mut c.milestones, &a.milestones);
    set_some(&mut c.max_steps, &a.max_steps);
    set(&mut c.seed, &a.seed);
    if let Some(b) = &a.backbone {
        c.backbone = b.parse().context("--backbone")?;
    }
    set_checkpointing(&mut c, a)?;
    set_some(&mut c.feature, &a.feature);
    set(&mut c.frustum_size, &a.frustum_size);
    set(&mut c.downscale, &a.downscale);
    set(&mut c.checkpoint_every, &a.checkpoint_every);
    set_some(&mut c.max_val_scenes, &a.max_val_scenes);
    c.bf16 |= a.bf16;
    c.no_ce_loss |= a.no_ce_loss;
    c.no_sem_scal_loss |= a.no_sem_scal_loss;
    c.no_geo_scal_loss |= a.no_geo_scal_loss;
    c.no_fp_loss |= a.no_fp_loss;
    c.no_relation_loss |= a.no_relation_loss;
    c.no_context_prior |= a.no_context_prior;
    // Paths relative to the working directory are stored absolute.
    let paths = [
        &mut c.data_root,
        &mut c.preprocess_root,
        &mut c.init,
        &mut c.backbone_weights,
    ];
    for p in paths.into_iter().flatten() {
        *p = absolute(p)?;
    }
    Ok(c)
}

/// Runs the command: in one process, or as one rank of an MPI job (`mpirun -np N monoscene
/// train ...`; a build with the `mpi` feature), where every rank trains its share of each
/// batch and rank 0 alone writes the run.
pub fn run(mut a: Args, ui: &Ui) -> Result<()> {
    let Some(host) = launcher_group()? else {
        return run_ranked(a, ui, None, None);
    };
    let (rank, size) = (host.rank(), host.size());
    let quiet = Ui {
        quiet: ui.quiet || rank > 0,
    };
    a.device.device = rank_device(&a.device.device);
    let device = a.device.open()?;
    let group = rank_group(host, &device, &quiet)?;
    monoscene::model::dist::with_group(group.clone(), || {
        run_ranked(a, &quiet, Some(&*group), Some(device))
    })
    .with_context(|| format!("rank {rank} of {size}"))
}

/// `--device cuda` on a rank of a launcher's job: the GPU of the rank's place among the ranks
/// of its machine (`cuda:LOCAL_RANK`, modulo the GPUs it sees: one when the launcher binds a
/// GPU per rank), so that each GPU trains one share. A numbered device is taken as given.
fn rank_device(spec: &str) -> String {
    let gpus = monoscene::model::device::cuda_count();
    match monoscene::model::dist::launcher_local_rank() {
        Some(local)
            if gpus > 0 && ["cuda", "gpu"].contains(&spec.trim().to_ascii_lowercase().as_str()) =>
        {
            format!("cuda:{}", local % gpus)
        }
        _ => spec.to_string(),
    }
}

/// The group a rank trains in: the launcher's, or on a GPU (a build with `nccl`) NCCL's over
/// it, which reduces the gradients and batch norm's statistics in GPU memory.
fn rank_group(
    host: std::sync::Arc<dyn Collective>,
    device: &candle_core::Device,
    ui: &Ui,
) -> Result<std::sync::Arc<dyn Collective>> {
    if !device.is_cuda() {
        return Ok(host);
    }
    #[cfg(feature = "nccl")]
    {
        let _ = ui;
        Ok(std::sync::Arc::new(monoscene::nccl::NcclGroup::new(
            host, device,
        )?))
    }
    #[cfg(not(feature = "nccl"))]
    {
        if !ui.quiet {
            eprintln!(
                "note: this build has no NCCL: the GPU ranks reduce through MPI in host memory \
                 (build with `--features nccl` to reduce in GPU memory)"
            );
        }
        Ok(host)
    }
}

/// The MPI job's group when an MPI launcher started this process among more than one rank.
fn launcher_group() -> Result<Option<std::sync::Arc<dyn Collective>>> {
    match monoscene::model::dist::launcher_ranks() {
        None | Some(0 | 1) => Ok(None),
        #[cfg(feature = "mpi")]
        Some(_) => {
            let timeout = match std::env::var("MONOSCENE_DIST_TIMEOUT") {
                Ok(s) => std::time::Duration::from_secs(s.trim().parse().with_context(|| {
                    format!(
                        "MONOSCENE_DIST_TIMEOUT={}: not a number of seconds",
                        common::printable(&s, 40)
                    )
                })?),
                Err(_) => monoscene::mpi::DEFAULT_TIMEOUT,
            };
            let g = monoscene::mpi::MpiGroup::from_launcher(timeout)?;
            Ok(g.map(|g| std::sync::Arc::new(g) as std::sync::Arc<dyn Collective>))
        }
        #[cfg(not(feature = "mpi"))]
        Some(n) => bail!(
            "started by an MPI launcher as one of {n} ranks, but this monoscene was built \
             without data-parallel training: build it with `--features mpi` (docs/training.md)"
        ),
    }
}

/// What must be the same on every rank of a run: the settings, the data and the checkpoint
/// it starts from. Rank 0's is broadcast and compared before the first step.
fn check_same_run(group: &dyn Collective, mine: String) -> Result<()> {
    let mut theirs = mine.clone().into_bytes();
    group.broadcast(0, &mut theirs)?;
    if theirs != mine.as_bytes() {
        let first = String::from_utf8_lossy(&theirs)
            .lines()
            .zip(mine.lines())
            .find(|(a, b)| a != b)
            .map(|(a, b)| {
                format!(
                    ": rank 0 has {}, this rank {}",
                    common::printable(a, 120),
                    common::printable(b, 120)
                )
            })
            .unwrap_or_default();
        bail!(
            "this rank's settings, data or checkpoint differ from rank 0's{first} (every rank \
             must see the same --config, dataset and run folder)"
        );
    }
    Ok(())
}

fn run_ranked(
    a: Args,
    ui: &Ui,
    group: Option<&dyn Collective>,
    device: Option<candle_core::Device>,
) -> Result<()> {
    let (c, out, resuming) = match &a.resume {
        Some(dir) => {
            check_resume_flags(&a)?;
            let file = dir.join("train.json");
            let mut c = TrainConfig::from_json_file(&file)?;
            c.validate()
                .with_context(|| format!("{}: not the settings of a run", file.display()))?;
            // A resumed run may be given a new budget.
            if let Some(n) = a.max_steps {
                c.max_steps = Some(n);
            }
            if let Some(n) = a.epochs {
                c.epochs = n;
            }
            set_checkpointing(&mut c, &a)?;
            (c, dir.clone(), true)
        }
        None => {
            let c = resolve(&a)?;
            let out = c.out.clone().context("--out RUN is required")?;
            (c, out, false)
        }
    };
    // Every option is checked before anything is written (the run folder, train.json).
    c.validate()?;
    let device = match device {
        Some(d) => d,
        None => a.device.open()?,
    };
    let dataset = c.dataset()?;
    let root = c.data_root.clone().context("--data-root is required")?;
    let cfg = c.model()?;
    let info = classes(dataset);
    let options = monoscene::train::TrainOptions {
        precision: common::precision(c.bf16),
        ..c.train_options(info.weights.clone())?
    };
    let fit_opts = FitOptions {
        memory_report: a.memory_report,
        ..c.fit_options()?
    };
    let sample_opts = c.sample_options(&cfg)?;
    common::check_memory(&cfg, 16, "training")?;
    let cache = c.preprocess_root.as_deref();
    let train = Arc::new(
        SceneDataset::open(dataset, &root, "train", cache, sample_opts)
            .with_context(|| format!("opening the training split of {}", root.display()))?,
    );
    let val = SceneDataset::open(
        dataset,
        &root,
        "val",
        cache,
        SampleOptions {
            train: false,
            ..sample_opts
        },
    )
    .with_context(|| format!("opening the validation split of {}", root.display()))?;
    if train.len() < fit_opts.batch_size {
        bail!(
            "{}: the training split has {} scenes, fewer than one batch of {}",
            root.display(),
            train.len(),
            fit_opts.batch_size
        );
    }
    if let Some(g) = group {
        let ranks = g.size();
        if !fit_opts.batch_size.is_multiple_of(ranks) {
            bail!(
                "--batch-size {} is the batch of all {ranks} ranks together: a multiple of {ranks}",
                fit_opts.batch_size
            );
        }
        let file_size = |p: &std::path::Path| std::fs::metadata(p).map_or(0, |m| m.len());
        let checkpoint = out.join("checkpoint.safetensors");
        let summary = format!(
            "{}\nranks {ranks}\ntraining scenes {} ({} .. {})\nvalidation scenes {}\ninit {:?} of {} bytes\ncheckpoint of {} bytes",
            c.to_json(),
            train.len(),
            train.name(0),
            train.name(train.len() - 1),
            val.len(),
            c.init,
            c.init.as_deref().map_or(0, file_size),
            if resuming { file_size(&checkpoint) } else { 0 },
        );
        check_same_run(g, summary)?;
    }
    // Rank 0 (or the one process) owns the run folder; the other ranks only read it.
    let writes = group.is_none_or(|g| g.rank() == 0);
    let run = RunDir::at(&out);
    let owned = match writes {
        false => None,
        true => {
            // The run's files, checked before the work: none may be an input (`--init`,
            // `--config`), a folder or a device. A new run that fails before its first
            // checkpoint leaves nothing.
            let mut outputs: Vec<PathBuf> = run.files().to_vec();
            outputs.extend(FRONT_END_FILES.iter().map(|f| out.join(f)));
            let inputs = Inputs::new(
                c.init
                    .iter()
                    .chain(&c.backbone_weights)
                    .chain(&a.config)
                    .map(PathBuf::as_path),
            );
            for f in &outputs {
                check_not_input(f, &inputs)?;
            }
            let new_files: Vec<PathBuf> = outputs
                .iter()
                .filter(|f| std::fs::symlink_metadata(f).is_err())
                .cloned()
                .collect();
            let created = OutDir::create(
                &out,
                &outputs.iter().map(PathBuf::as_path).collect::<Vec<_>>(),
            )?;
            // The folder is this process's from here on; nothing of it was written before.
            let lock = run.lock()?;
            if !resuming && run.has_checkpoint() {
                bail!(
                    "{} already holds a run; continue it with --resume {0} or choose another --out",
                    out.display()
                );
            }
            Some((created, lock, new_files))
        }
    };
    let job = Job {
        c: &c,
        cfg: &cfg,
        run: &run,
        resuming,
        writes,
        fit_opts,
        options,
        device,
    };
    let data = FitData {
        train,
        val: Some(&val),
        class_names: &info.names,
    };
    let trained = train_in(job, data, ui);
    let Some((created, lock, new_files)) = owned else {
        return trained.map(|_| ());
    };
    if trained.is_ok() || run.has_checkpoint() {
        // A checkpoint was written: the run can be resumed from it.
        created.keep();
    } else if !resuming {
        for f in &new_files {
            let _ = std::fs::remove_file(f);
        }
    }
    drop(lock);
    let state = trained?;
    ui.info(format!(
        "the run is at step {} ({:.0} s of training); best validation mIoU {:.2} %; files in {}",
        state.step,
        state.train_seconds,
        100.0 * state.best_miou.max(0.0),
        out.display()
    ));
    if let Some((calls, secs)) = group.and_then(|g| g.spent()) {
        ui.info(format!(
            "data-parallel: {} ranks, {calls} collective operations, {secs:.1} s in them \
             (waiting for the other ranks included)",
            group.map_or(1, |g| g.size())
        ));
    }
    Ok(())
}

/// The files of a run folder that the command writes beside the library's ([`RunDir::files`]).
const FRONT_END_FILES: [&str; 2] = ["train.json", "curves.png"];

/// A run to train: its settings and folder.
struct Job<'a> {
    c: &'a TrainConfig,
    cfg: &'a Config,
    run: &'a RunDir,
    /// The folder holds a run to continue.
    resuming: bool,
    /// This process writes the run (rank 0 of a data-parallel run, or the one process); the
    /// other ranks read its checkpoint to resume and write nothing.
    writes: bool,
    fit_opts: FitOptions,
    options: monoscene::train::TrainOptions,
    device: candle_core::Device,
}

/// Trains `job.run` (a new run, or the resumed one) to the end of its budget.
fn train_in(job: Job, data: FitData, ui: &Ui) -> Result<RunState> {
    let Job {
        c,
        cfg,
        run,
        resuming,
        writes,
        fit_opts,
        options,
        device,
    } = job;
    let out = &run.dir;
    let mut trainer = Trainer::new(cfg, options, c.init.as_deref(), &device)?;
    // Also for a resumed run that stopped before its first checkpoint: it starts from step 0.
    if let (Some(path), false) = (&c.backbone_weights, run.has_checkpoint()) {
        let file = WeightFile::open(path)?;
        trainer
            .load_backbone(&file)
            .context("loading the backbone's ImageNet weights (--backbone-weights)")?;
    }
    let batches =
        LoaderConfig::train(fit_opts.batch_size, fit_opts.seed).batches_in(data.train.len());
    if !writes {
        let state = match resuming {
            true => run
                .restore(&mut trainer, batches)
                .with_context(|| format!("resuming {}", out.display()))?
                .unwrap_or_default(),
            false => RunState::default(),
        };
        return Ok(fit(&mut trainer, data, &fit_opts, run, state, &mut Silent)?);
    }
    let state = if resuming {
        let s = run
            .resume(&mut trainer, batches, &FRONT_END_FILES)
            .with_context(|| format!("resuming {}", out.display()))?;
        match s.step {
            0 => ui.info(format!(
                "{} was stopped before its first checkpoint: training from step 0",
                out.display()
            )),
            n => ui.info(format!(
                "resuming {} at step {n} (epoch {})",
                out.display(),
                s.epoch
            )),
        }
        s
    } else {
        // A folder of a run stopped before its first checkpoint is started again.
        run.start(&FRONT_END_FILES)?;
        write_atomic(&out.join("train.json"), c.to_json().as_bytes())?;
        RunState::default()
    };
    let total = fit_opts.max_steps.unwrap_or(usize::MAX).min(
        fit_opts
            .epochs
            .saturating_mul(batches.div_ceil(fit_opts.accumulate.max(1))),
    );
    let mut curves = Curves::new(out.clone(), ui, Some(total));
    let state = fit(&mut trainer, data, &fit_opts, run, state, &mut curves)?;
    curves.bar().finish_and_clear();
    Ok(state)
}
