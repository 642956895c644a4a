//! The data-parallel group of an MPI job (`mpirun -np N monoscene train ...`, or Slurm's
//! `srun`): [`MpiGroup`], a [`Collective`] over the MPI library the build links (Open MPI from
//! Debian's packages; the `mpi` crate). Every reduction gathers to rank 0, sums in rank order
//! and broadcasts, so that every rank holds the same bits, those of one process.
//!
//! Faults: a rank that dies or exits with an error ends the job (the launcher notices it and
//! stops the others); a collective operation that waits longer than its timeout (a rank that
//! hangs) prints which rank waited and exits, which ends the job the same way.

use monoscene_model::dist::{Collective, DistError};
use mpi::topology::SimpleCommunicator;
use mpi::traits::*;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How long a collective operation waits by default (`MONOSCENE_DIST_TIMEOUT`, seconds).
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(300);

/// The ranks of an MPI job.
pub struct MpiGroup {
    world: Mutex<SimpleCommunicator>,
    rank: usize,
    size: usize,
    /// Milliseconds since `epoch` at which the running operation started (0: none).
    busy_since: Arc<AtomicU64>,
    /// Operations run, and microseconds spent in them.
    calls: AtomicU64,
    micros: AtomicU64,
    epoch: Instant,
    // Finalizes MPI when the group is dropped; kept last.
    _universe: mpi::environment::Universe,
}

// SAFETY: MPI is initialised at `Threading::Serialized`; every call goes through the `world`
// mutex, so no two threads call MPI at once.
unsafe impl Send for MpiGroup {}
// SAFETY: as above.
unsafe impl Sync for MpiGroup {}

impl MpiGroup {
    /// The job's group when this process was started by an MPI launcher, `None` for a plain
    /// process (which then needs no MPI runtime at all). `timeout` bounds each collective
    /// operation.
    pub fn from_launcher(timeout: Duration) -> Result<Option<Self>, DistError> {
        if monoscene_model::dist::launcher_ranks().is_none() {
            return Ok(None);
        }
        let (universe, _) = mpi::initialize_with_threading(mpi::Threading::Serialized)
            .ok_or_else(|| DistError::Transport("MPI was initialised already".into()))?;
        let world = universe.world();
        let (rank, size) = (world.rank() as usize, world.size() as usize);
        let busy_since = Arc::new(AtomicU64::new(0));
        let epoch = Instant::now();
        let watched = Arc::clone(&busy_since);
        // The watchdog: a wait beyond the timeout ends this process, and so the job.
        std::thread::spawn(move || loop {
            std::thread::sleep(Duration::from_millis(500));
            let since = watched.load(Ordering::Acquire);
            if since == 0 {
                continue;
            }
            let waited = (epoch.elapsed().as_millis() as u64).saturating_sub(since);
            if waited > timeout.as_millis() as u64 {
                eprintln!(
                    "monoscene: rank {rank} of {size}: waited over {} s for the other ranks \
                     (one hangs or died); ending the job",
                    timeout.as_secs()
                );
                std::process::exit(3);
            }
        });
        Ok(Some(MpiGroup {
            world: Mutex::new(world),
            rank,
            size,
            busy_since,
            calls: AtomicU64::new(0),
            micros: AtomicU64::new(0),
            epoch,
            _universe: universe,
        }))
    }

    /// Runs `f` on the communicator, watched by the timeout.
    fn call<R>(&self, f: impl FnOnce(&SimpleCommunicator) -> R) -> Result<R, DistError> {
        let world = self
            .world
            .lock()
            .map_err(|_| DistError::Transport("the MPI communicator's lock is poisoned".into()))?;
        // 1 ms at least, so that 0 keeps meaning "idle".
        let now = self.epoch.elapsed().as_millis() as u64 + 1;
        self.busy_since.store(now, Ordering::Release);
        let t = Instant::now();
        let r = f(&world);
        self.busy_since.store(0, Ordering::Release);
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.micros
            .fetch_add(t.elapsed().as_micros() as u64, Ordering::Relaxed);
        Ok(r)
    }

    /// The sum over the ranks of `buf`, in rank order: rank 0 gathers every rank's values, a
    /// bounded chunk at a time, adds them rank by rank and broadcasts the sums. MPI's own
    /// reductions may associate the terms in any order; this keeps the bits of one process
    /// whose batch holds the ranks' scenes in rank order (and of [`ThreadGroup`]).
    ///
    /// [`ThreadGroup`]: monoscene_model::dist::ThreadGroup
    fn reduce<T>(&self, buf: &mut [T]) -> Result<(), DistError>
    where
        T: Copy + Default + Equivalence + std::ops::AddAssign,
    {
        /// Values per gather: rank 0 holds this many from each rank at a time.
        const CHUNK: usize = 1 << 20;
        // Every rank reduces as many values: checked first, as MPI cannot.
        let mut first = [buf.len() as u64];
        self.call(|w| w.process_at_rank(0).broadcast_into(&mut first[..]))?;
        if first[0] != buf.len() as u64 {
            return Err(DistError::Mismatch(format!(
                "rank 0 reduces {} values, rank {} {}",
                first[0],
                self.rank,
                buf.len()
            )));
        }
        let mut all = Vec::new();
        for chunk in buf.chunks_mut(CHUNK) {
            let k = chunk.len();
            self.call(|w| {
                let root = w.process_at_rank(0);
                if self.rank == 0 {
                    all.resize(k * self.size, T::default());
                    root.gather_into_root(&chunk[..], &mut all[..k * self.size]);
                    for (i, v) in chunk.iter_mut().enumerate() {
                        for r in 1..self.size {
                            *v += all[r * k + i];
                        }
                    }
                } else {
                    root.gather_into(&chunk[..]);
                }
                root.broadcast_into(chunk);
            })?;
        }
        Ok(())
    }
}

impl Collective for MpiGroup {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.size
    }
    fn all_reduce_f32(&self, buf: &mut [f32]) -> Result<(), DistError> {
        self.reduce(buf)
    }
    fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<(), DistError> {
        self.reduce(buf)
    }
    fn broadcast(&self, root: usize, buf: &mut Vec<u8>) -> Result<(), DistError> {
        if root >= self.size {
            return Err(DistError::Mismatch(format!(
                "broadcast from rank {root} of {}",
                self.size
            )));
        }
        let mut len = [buf.len() as u64];
        self.call(|w| w.process_at_rank(root as i32).broadcast_into(&mut len[..]))?;
        let len = usize::try_from(len[0])
            .map_err(|_| DistError::Mismatch(format!("a broadcast of {} bytes", len[0])))?;
        buf.resize(len, 0);
        self.call(|w| w.process_at_rank(root as i32).broadcast_into(&mut buf[..]))
    }
    fn barrier(&self) -> Result<(), DistError> {
        self.call(|w| w.barrier())
    }
    fn spent(&self) -> Option<(u64, f64)> {
        let micros = self.micros.load(Ordering::Relaxed);
        Some((self.calls.load(Ordering::Relaxed), micros as f64 * 1e-6))
    }
}
