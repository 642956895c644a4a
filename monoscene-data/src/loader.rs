//! Batching loader: samples are prepared in parallel (rayon) on a background thread and handed
//! over through a bounded queue, so at most a fixed number of batches wait in memory.

use crate::error::{DataError, Result};
use crate::rng::Rng;
use crate::sample::{Batch, Sample};
use candle_core::Device;
use rayon::prelude::*;
use std::sync::mpsc::{sync_channel, Receiver, RecvError, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;

/// Anything that produces samples by index. `rng` is the sample's own random stream (for
/// augmentation), derived from the loader seed, the epoch and the index.
pub trait SampleSource: Send + Sync {
    /// Number of samples.
    fn len(&self) -> usize;

    /// True without samples.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Prepares sample `index`.
    fn sample(&self, index: usize, rng: &mut Rng) -> Result<Sample>;
}

impl SampleSource for crate::nyu::NyuDataset {
    fn len(&self) -> usize {
        self.scans.len()
    }
    fn sample(&self, index: usize, rng: &mut Rng) -> Result<Sample> {
        crate::nyu::NyuDataset::sample(self, index, rng)
    }
}

impl SampleSource for crate::kitti::KittiDataset {
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn sample(&self, index: usize, rng: &mut Rng) -> Result<Sample> {
        crate::kitti::KittiDataset::sample(self, index, rng)
    }
}

impl SampleSource for crate::kitti360::Kitti360Dataset {
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn sample(&self, index: usize, rng: &mut Rng) -> Result<Sample> {
        crate::kitti360::Kitti360Dataset::sample(self, index, rng)
    }
}

/// Loader settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderConfig {
    /// Samples per batch.
    pub batch_size: usize,
    /// Shuffle the order every epoch (training).
    pub shuffle: bool,
    /// Drop the last incomplete batch (training).
    pub drop_last: bool,
    /// Seed of the order and of the augmentation streams.
    pub seed: u64,
    /// Batches prepared ahead of the consumer (at least 1).
    pub prefetch: usize,
    /// `(rank, ranks)` of data-parallel training: this rank's share of every batch (the
    /// `rank`-th of `ranks` equal parts of the one seeded order's batches); `(0, 1)` alone.
    pub share: (usize, usize),
}

impl LoaderConfig {
    /// Training: shuffled, incomplete last batch dropped, 2 batches of prefetch.
    pub fn train(batch_size: usize, seed: u64) -> Self {
        LoaderConfig {
            batch_size,
            shuffle: true,
            drop_last: true,
            seed,
            prefetch: 2,
            share: (0, 1),
        }
    }

    /// The batches an epoch of `n` samples makes.
    pub fn batches_in(&self, n: usize) -> usize {
        let bs = self.batch_size.max(1);
        if self.drop_last {
            n / bs
        } else {
            n.div_ceil(bs)
        }
    }

    /// Evaluation: in order, every sample.
    pub fn eval(batch_size: usize) -> Self {
        LoaderConfig {
            batch_size,
            shuffle: false,
            drop_last: false,
            seed: 0,
            prefetch: 2,
            share: (0, 1),
        }
    }
}

/// Produces the batches of a dataset epoch by epoch.
pub struct Loader<D: SampleSource + 'static> {
    dataset: Arc<D>,
    config: LoaderConfig,
    device: Device,
}

impl<D: SampleSource + 'static> Loader<D> {
    /// A loader over `dataset` whose batches live on `device`.
    pub fn new(dataset: D, config: LoaderConfig, device: Device) -> Result<Self> {
        Self::from_arc(Arc::new(dataset), config, device)
    }

    /// A loader over a shared dataset.
    pub fn from_arc(dataset: Arc<D>, config: LoaderConfig, device: Device) -> Result<Self> {
        if config.batch_size == 0 {
            return Err(DataError::Invalid("batch size must be at least 1".into()));
        }
        let (rank, ranks) = config.share;
        // Every rank takes as many batches, of as many samples: whole batches only.
        if rank >= ranks
            || !config.batch_size.is_multiple_of(ranks)
            || ranks > 1 && !config.drop_last
        {
            return Err(DataError::Invalid(format!(
                "a batch of {} cannot be shared by {ranks} ranks equally (rank {rank})",
                config.batch_size
            )));
        }
        Ok(Loader {
            dataset,
            config,
            device,
        })
    }

    /// The dataset.
    pub fn dataset(&self) -> &D {
        &self.dataset
    }

    /// The sample order of `epoch`, cut into batches; with a [`LoaderConfig::share`], this
    /// rank's part of each.
    pub fn batches(&self, epoch: u64) -> Vec<Vec<usize>> {
        let n = self.dataset.len();
        let mut order: Vec<usize> = (0..n).collect();
        if self.config.shuffle {
            Rng::derive(self.config.seed, epoch).shuffle(&mut order);
        }
        let bs = self.config.batch_size;
        let mut out: Vec<Vec<usize>> = order.chunks(bs).map(|c| c.to_vec()).collect();
        if self.config.drop_last && out.last().is_some_and(|b| b.len() < bs) {
            out.pop();
        }
        let (rank, ranks) = self.config.share;
        if ranks > 1 {
            for b in &mut out {
                let (start, end) = (b.len() * rank / ranks, b.len() * (rank + 1) / ranks);
                *b = b[start..end].to_vec();
            }
        }
        out
    }

    /// Number of batches per epoch.
    pub fn len(&self) -> usize {
        self.config.batches_in(self.dataset.len())
    }

    /// True when an epoch has no batch.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Starts epoch `epoch`: a background thread prepares the batches in order.
    pub fn epoch(&self, epoch: u64) -> Epoch {
        let batches = self.batches(epoch);
        let n_batches = batches.len();
        let prefetch = self.config.prefetch.max(1);
        let (tx, rx) = sync_channel::<Result<Batch>>(prefetch);
        let dataset = Arc::clone(&self.dataset);
        let device = self.device.clone();
        let seed = self.config.seed;
        let n = self.dataset.len() as u64;
        let handle = std::thread::spawn(move || {
            // `prefetch` batches are prepared together (in parallel), then queued in order.
            for window in batches.chunks(prefetch) {
                let jobs: Vec<(usize, usize)> = window
                    .iter()
                    .enumerate()
                    .flat_map(|(b, idx)| idx.iter().map(move |&i| (b, i)))
                    .collect();
                let samples: Vec<Result<Sample>> = jobs
                    .par_iter()
                    .map(|&(_, i)| {
                        let stream = epoch.wrapping_mul(n).wrapping_add(i as u64);
                        let mut rng = Rng::derive(seed, stream);
                        let mut sample = dataset.sample(i, &mut rng)?;
                        // The network's draws for this sample, apart from the data's.
                        sample.draw_key = Some(Rng::derive(seed ^ DRAW_SALT, stream).next_u64());
                        Ok(sample)
                    })
                    .collect();
                let mut it = samples.into_iter();
                for idx in window {
                    let chunk: Result<Vec<Sample>> = it.by_ref().take(idx.len()).collect();
                    let batch = chunk.and_then(|s| Batch::collate(&s, &device));
                    let failed = batch.is_err();
                    if tx.send(batch).is_err() || failed {
                        return;
                    }
                }
            }
        });
        Epoch {
            rx: Some(rx),
            handle: Some(handle),
            remaining: n_batches,
        }
    }
}

/// Separates the streams of the network's draws ([`Sample::draw_key`]) from the data's.
const DRAW_SALT: u64 = 0x6472_6f70_636f_6e6e;

/// The batches of one epoch, in order. Dropping it stops the background preparation.
pub struct Epoch {
    rx: Option<Receiver<Result<Batch>>>,
    handle: Option<JoinHandle<()>>,
    remaining: usize,
}

impl Iterator for Epoch {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        let rx = self.rx.as_ref()?;
        match receive(rx) {
            Ok(b) => {
                self.remaining = self.remaining.saturating_sub(1);
                if b.is_err() {
                    self.remaining = 0;
                }
                Some(b)
            }
            Err(_) => {
                // The producer finished (or stopped); report a panic once.
                self.remaining = 0;
                self.rx = None;
                match self.handle.take().map(|h| h.join()) {
                    Some(Err(_)) => {
                        Some(Err(DataError::Invalid("the loader thread panicked".into())))
                    }
                    _ => None,
                }
            }
        }
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        (0, Some(self.remaining))
    }
}

impl Drop for Epoch {
    fn drop(&mut self) {
        // Closing the queue makes the producer's next send fail, so it stops.
        self.rx.take();
        if let Some(h) = self.handle.take() {
            // On the pool the producer may need this thread to finish its batch.
            while rayon::current_thread_index().is_some() && !h.is_finished() {
                wait_on_pool();
            }
            let _ = h.join();
        }
    }
}

/// The next message of `rx`. The producer prepares its batches with rayon: a consumer that is
/// itself a thread of the pool (a program run on it, as `monoscene` runs its commands) runs the
/// pool's jobs while it waits instead of blocking, or a pool of one thread would wait forever.
fn receive<T>(rx: &Receiver<T>) -> std::result::Result<T, RecvError> {
    if rayon::current_thread_index().is_none() {
        return rx.recv();
    }
    loop {
        match rx.try_recv() {
            Ok(v) => return Ok(v),
            Err(TryRecvError::Disconnected) => return Err(RecvError),
            Err(TryRecvError::Empty) => wait_on_pool(),
        }
    }
}

/// One wait of a polling loop: a pending job of the pool, where the caller is one of its
/// threads and there is one, else a short sleep.
fn wait_on_pool() {
    if rayon::yield_now() != Some(rayon::Yield::Executed) {
        std::thread::sleep(std::time::Duration::from_micros(200));
    }
}
