//! Data-parallel training's collective operations: the one small interface that synchronised
//! batch norm and the trainer's gradient averaging use ([`Collective`]), the group the current
//! thread belongs to ([`with_group`]), and ranks as threads of one process ([`ThreadGroup`]),
//! which the tests use and which runs several ranks on one machine without a launcher.
//!
//! Every reduction gives every rank the same bits, so that ranks that start equal stay equal
//! (the thread ranks and MPI sum in rank order, NCCL in its ring's).

use candle_core::backend::{BackendDevice, BackendStorage};
use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use std::cell::RefCell;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Why a collective operation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DistError {
    /// Another rank failed or exited.
    #[error("rank {rank} of {size} failed: {why}")]
    PeerFailed {
        /// The rank that failed.
        rank: usize,
        /// The ranks of the group.
        size: usize,
        /// What it reported (or that it exited).
        why: String,
    },
    /// Ranks did not all arrive within the timeout.
    #[error("ranks {missing:?} of {size} did not answer within {secs} s")]
    Timeout {
        /// The ranks that were waited for.
        missing: Vec<usize>,
        /// The ranks of the group.
        size: usize,
        /// The timeout, seconds.
        secs: u64,
    },
    /// The ranks disagree on what they exchange (a length, a setting).
    #[error("the ranks disagree: {0}")]
    Mismatch(String),
    /// The transport failed (MPI, NCCL).
    #[error("{0}")]
    Transport(String),
}

/// What data parallelism needs of a collective library: element-wise sums over the ranks
/// (every rank gets the same result), a broadcast, and a barrier.
pub trait Collective: Send + Sync {
    /// This process's (or thread's) rank, `0..size`.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn size(&self) -> usize;
    /// Replaces `buf` on every rank by the element-wise sum over the ranks of their `buf`.
    fn all_reduce_f32(&self, buf: &mut [f32]) -> Result<(), DistError>;
    /// [`Collective::all_reduce_f32`] in f64 (batch-norm statistics, metric counts).
    fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<(), DistError>;
    /// Replaces `buf` on every rank by rank `root`'s.
    fn broadcast(&self, root: usize, buf: &mut Vec<u8>) -> Result<(), DistError>;
    /// Returns when every rank has called it.
    fn barrier(&self) -> Result<(), DistError>;
    /// The operations run so far and the seconds spent in them (waiting for the other ranks
    /// included), where the transport counts them; a GPU transport's until they are queued.
    fn spent(&self) -> Option<(u64, f64)> {
        None
    }
    /// The element-wise sum over the ranks of their `t` (f32 or f64, any shape), on `t`'s
    /// device. This default goes through host buffers ([`Collective::all_reduce_f32`]); a
    /// transport that reduces device memory (NCCL) overrides it.
    fn all_reduce_tensor(&self, t: &Tensor) -> candle_core::Result<Tensor> {
        host_all_reduce(self, t)
    }
}

/// [`Collective::all_reduce_tensor`] through host buffers: `t` copied to the host, reduced with
/// `group`'s [`Collective::all_reduce_f32`] (or f64), and copied back to its device.
pub fn host_all_reduce<C: Collective + ?Sized>(
    group: &C,
    t: &Tensor,
) -> candle_core::Result<Tensor> {
    let wrap = candle_core::Error::wrap;
    let flat = t.flatten_all()?;
    let summed = match t.dtype() {
        DType::F32 => {
            let mut v = flat.to_vec1::<f32>()?;
            group.all_reduce_f32(&mut v).map_err(wrap)?;
            Tensor::from_vec(v, t.shape(), t.device())?
        }
        DType::F64 => {
            let mut v = flat.to_vec1::<f64>()?;
            group.all_reduce_f64(&mut v).map_err(wrap)?;
            Tensor::from_vec(v, t.shape(), t.device())?
        }
        d => candle_core::bail!("all-reduce of {d:?}: f32 or f64 only"),
    };
    Ok(summed)
}

/// `t` itself, whose gradient is the sum over `group`'s ranks of their gradients: the
/// adjoint of a sum over the ranks (synchronised batch norm's statistics), each rank's loss
/// depending on every rank's contribution.
pub fn sum_gradients(group: Arc<dyn Collective>, t: &Tensor) -> candle_core::Result<Tensor> {
    t.apply_op1(GradientSum(group))
}

/// The op of [`sum_gradients`]: a copy forward, an all-reduce backward.
struct GradientSum(Arc<dyn Collective>);

impl GradientSum {
    fn copy<S>(s: &S, l: &Layout) -> candle_core::Result<(S, Shape)>
    where
        S: BackendStorage,
        S::Device: BackendDevice<Storage = S>,
    {
        let mut out = s.device().zeros_impl(l.shape(), s.dtype())?;
        s.copy_strided_src(&mut out, 0, l)?;
        Ok((out, l.shape().clone()))
    }
}

impl CustomOp1 for GradientSum {
    fn name(&self) -> &'static str {
        "gradient-sum-over-ranks"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        Self::copy(s, l)
    }
    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        Self::copy(s, l)
    }
    fn bwd(&self, _: &Tensor, _: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        self.0.all_reduce_tensor(&grad.contiguous()?).map(Some)
    }
}

thread_local! {
    static GROUP: RefCell<Option<Arc<dyn Collective>>> = const { RefCell::new(None) };
}

/// Runs `f` with `group` as this thread's group: training-mode batch norm inside it takes its
/// statistics over all the group's ranks ([`current`]).
pub fn with_group<R>(group: Arc<dyn Collective>, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Arc<dyn Collective>>);
    impl Drop for Restore {
        fn drop(&mut self) {
            GROUP.with(|g| *g.borrow_mut() = self.0.take());
        }
    }
    let _restore = Restore(GROUP.with(|g| g.borrow_mut().replace(group)));
    f()
}

/// This thread's group when it has more than one rank.
pub fn current() -> Option<Arc<dyn Collective>> {
    GROUP.with(|g| g.borrow().clone()).filter(|g| g.size() > 1)
}

/// The environment variables by which MPI launchers (Open MPI's `mpirun`, MPICH's Hydra,
/// Slurm's `srun` with PMI) give a process its world size.
pub const LAUNCHER_SIZE_VARS: [&str; 3] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "MPI_LOCALNRANKS"];

/// The number of ranks an MPI launcher started this process among, when one did.
pub fn launcher_ranks() -> Option<usize> {
    LAUNCHER_SIZE_VARS
        .iter()
        .find_map(|v| std::env::var(v).ok()?.trim().parse().ok())
}

/// The environment variables by which MPI launchers give a process its rank among those of
/// its machine (which GPU it takes). Slurm's last: a launcher started inside an allocation (MPICH's Hydra) leaves its own
/// proxies' `SLURM_LOCALID` to every rank.
pub const LAUNCHER_LOCAL_RANK_VARS: [&str; 3] = [
    "OMPI_COMM_WORLD_LOCAL_RANK",
    "MPI_LOCALRANKID",
    "SLURM_LOCALID",
];

/// This process's rank among the launcher's processes on this machine, when a launcher says.
pub fn launcher_local_rank() -> Option<usize> {
    LAUNCHER_LOCAL_RANK_VARS
        .iter()
        .find_map(|v| std::env::var(v).ok()?.trim().parse().ok())
}

/// How long a [`ThreadGroup`] rank waits for the others by default.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(600);

/// Ranks as threads of one process: [`ThreadGroup::new`] makes one handle per rank, each
/// moved to its thread. A handle dropped while the others still exchange (its thread ended
/// or panicked) fails their next operation with [`DistError::PeerFailed`] naming it.
pub struct ThreadGroup {
    shared: Arc<Shared>,
    rank: usize,
}

struct Shared {
    size: usize,
    timeout: Duration,
    state: Mutex<State>,
    arrived: Condvar,
}

struct State {
    round: u64,
    slots: Vec<Option<Vec<u8>>>,
    done: Option<Arc<Vec<Vec<u8>>>>,
    failed: Option<(usize, String)>,
}

impl ThreadGroup {
    /// `size` handles, rank `i` at index `i`, waiting at most [`DEFAULT_TIMEOUT`].
    pub fn new(size: usize) -> Vec<ThreadGroup> {
        Self::with_timeout(size, DEFAULT_TIMEOUT)
    }

    /// `size` handles whose operations wait at most `timeout` for the others.
    pub fn with_timeout(size: usize, timeout: Duration) -> Vec<ThreadGroup> {
        let shared = Arc::new(Shared {
            size,
            timeout,
            state: Mutex::new(State {
                round: 0,
                slots: vec![None; size],
                done: None,
                failed: None,
            }),
            arrived: Condvar::new(),
        });
        (0..size)
            .map(|rank| ThreadGroup {
                shared: Arc::clone(&shared),
                rank,
            })
            .collect()
    }

    /// Runs `f` on `size` ranks, each a thread of its own holding its handle; their results in
    /// rank order. A rank that panics fails the others' next operation, and its panic goes on
    /// here.
    pub fn run<R: Send>(size: usize, f: impl Fn(ThreadGroup) -> R + Sync) -> Vec<R> {
        std::thread::scope(|s| {
            let f = &f;
            let handles: Vec<_> = Self::new(size)
                .into_iter()
                .map(|g| s.spawn(move || f(g)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        })
    }

    /// Marks this rank failed: the others' operations fail naming it, with `why`.
    pub fn fail(&self, why: &str) {
        let mut s = self.lock();
        if s.failed.is_none() {
            s.failed = Some((self.rank, why.chars().take(200).collect()));
        }
        self.shared.arrived.notify_all();
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A rank that panicked while holding the lock leaves the state as it was.
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Every rank's `mine`, in rank order (all-gather).
    fn exchange(&self, mine: Vec<u8>) -> Result<Arc<Vec<Vec<u8>>>, DistError> {
        let size = self.shared.size;
        let failed = |s: &State| {
            s.failed.as_ref().map(|(rank, why)| DistError::PeerFailed {
                rank: *rank,
                size,
                why: why.clone(),
            })
        };
        let mut s = self.lock();
        if let Some(e) = failed(&s) {
            return Err(e);
        }
        let round = s.round;
        s.slots[self.rank] = Some(mine);
        if s.slots.iter().all(Option::is_some) {
            let all = s.slots.iter_mut().map(|v| v.take().unwrap_or_default());
            s.done = Some(Arc::new(all.collect()));
            s.round += 1;
            self.shared.arrived.notify_all();
        }
        let deadline = Instant::now() + self.shared.timeout;
        while s.round == round {
            if let Some(e) = failed(&s) {
                return Err(e);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                let missing = (0..size).filter(|&r| s.slots[r].is_none()).collect();
                return Err(DistError::Timeout {
                    missing,
                    size,
                    secs: self.shared.timeout.as_secs(),
                });
            }
            s = self
                .shared
                .arrived
                .wait_timeout(s, left)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        // The round this rank joined is complete; a later one cannot complete without it.
        s.done
            .clone()
            .ok_or_else(|| DistError::Transport("a completed round without its data".into()))
    }

    fn reduce<T: Copy + std::ops::AddAssign>(
        &self,
        buf: &mut [T],
        to_bytes: impl Fn(&[T]) -> Vec<u8>,
        from_bytes: impl Fn(&[u8]) -> Vec<T>,
    ) -> Result<(), DistError> {
        let all = self.exchange(to_bytes(buf))?;
        let parts: Vec<Vec<T>> = all.iter().map(|b| from_bytes(b)).collect();
        if let Some((r, p)) = parts.iter().enumerate().find(|(_, p)| p.len() != buf.len()) {
            return Err(DistError::Mismatch(format!(
                "rank {r} reduces {} values, rank {} {}",
                p.len(),
                self.rank,
                buf.len()
            )));
        }
        for (i, v) in buf.iter_mut().enumerate() {
            let mut sum = parts[0][i];
            for p in &parts[1..] {
                sum += p[i];
            }
            *v = sum;
        }
        Ok(())
    }
}

impl Drop for ThreadGroup {
    fn drop(&mut self) {
        // A rank that leaves mid-run is a failure for the ranks still waiting on it; one that
        // leaves after the others is not noticed by anyone.
        let why = if std::thread::panicking() {
            "its thread panicked"
        } else {
            "it exited"
        };
        self.fail(why);
    }
}

impl Collective for ThreadGroup {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.shared.size
    }
    fn all_reduce_f32(&self, buf: &mut [f32]) -> Result<(), DistError> {
        self.reduce(
            buf,
            |b| b.iter().flat_map(|v| v.to_le_bytes()).collect(),
            |b| {
                b.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect()
            },
        )
    }
    fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<(), DistError> {
        self.reduce(
            buf,
            |b| b.iter().flat_map(|v| v.to_le_bytes()).collect(),
            |b| {
                b.chunks_exact(8)
                    .map(|c| {
                        let mut a = [0u8; 8];
                        a.copy_from_slice(c);
                        f64::from_le_bytes(a)
                    })
                    .collect()
            },
        )
    }
    fn broadcast(&self, root: usize, buf: &mut Vec<u8>) -> Result<(), DistError> {
        let size = self.shared.size;
        if root >= size {
            return Err(DistError::Mismatch(format!(
                "broadcast from rank {root} of {size}"
            )));
        }
        let all = self.exchange(std::mem::take(buf))?;
        *buf = all[root].clone();
        Ok(())
    }
    fn barrier(&self) -> Result<(), DistError> {
        self.exchange(Vec::new()).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thread_ranks_reduce_broadcast_and_name_a_failed_rank() {
        let out = ThreadGroup::run(3, |g| {
            let r = g.rank() as f32;
            let mut a = vec![r, 1.0, 0.5 * r];
            g.all_reduce_f32(&mut a).unwrap();
            let mut b = vec![r as f64 + 0.25; 2];
            g.all_reduce_f64(&mut b).unwrap();
            let mut c = vec![g.rank() as u8; g.rank() + 1];
            g.broadcast(2, &mut c).unwrap();
            g.barrier().unwrap();
            (a, b, c)
        });
        for (a, b, c) in &out {
            assert_eq!(a, &[3.0, 3.0, 1.5]);
            assert_eq!(b, &[3.75, 3.75]);
            assert_eq!(c, &[2, 2, 2]);
        }

        // A rank that leaves: the other's next operation names it, within the timeout.
        let mut ranks = ThreadGroup::with_timeout(2, Duration::from_secs(30));
        let second = ranks.pop().unwrap();
        let first = ranks.pop().unwrap();
        let t = Instant::now();
        let h = std::thread::spawn(move || {
            let mut v = vec![1.0f32];
            first.all_reduce_f32(&mut v)
        });
        drop(second);
        let e = h.join().unwrap().unwrap_err();
        assert_eq!(
            e,
            DistError::PeerFailed {
                rank: 1,
                size: 2,
                why: "it exited".into()
            }
        );
        assert!(t.elapsed() < Duration::from_secs(30));

        // One that never answers: a timeout naming it.
        let mut ranks = ThreadGroup::with_timeout(2, Duration::from_millis(50));
        let _silent = ranks.pop().unwrap();
        let e = ranks[0].barrier().unwrap_err();
        assert!(
            matches!(e, DistError::Timeout { ref missing, .. } if missing == &[1]),
            "{e}"
        );

        // Ranks that reduce buffers of different lengths.
        let errs = ThreadGroup::run(2, |g| {
            let mut v = vec![0.0f64; 1 + g.rank()];
            g.all_reduce_f64(&mut v).unwrap_err()
        });
        assert!(errs.iter().all(|e| matches!(e, DistError::Mismatch(_))));
    }

    /// Tensors reduce through the host buffers; `sum_gradients` passes values and sums the
    /// ranks' gradients.
    #[test]
    fn tensors_reduce_and_gradients_sum_over_ranks() {
        use candle_core::{Device, Var};
        let out = ThreadGroup::run(2, |g| {
            let g: Arc<dyn Collective> = Arc::new(g);
            let r = g.rank() as f64;
            let t = Tensor::new(&[r, 2.0 * r + 1.0], &Device::Cpu).unwrap();
            let sum: Vec<f64> = g.all_reduce_tensor(&t).unwrap().to_vec1().unwrap();
            let x = Var::new(&[1f32, 2.0, 3.0], &Device::Cpu).unwrap();
            let y = sum_gradients(g.clone(), x.as_tensor()).unwrap();
            // Rank r's loss weighs the values by r + 1.
            let loss = (&y * (r + 1.0)).unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            let gx: Vec<f32> = grads.get(x.as_tensor()).unwrap().to_vec1().unwrap();
            (sum, y.to_vec1::<f32>().unwrap(), gx)
        });
        for (sum, y, gx) in &out {
            assert_eq!(sum, &[1.0, 4.0]);
            assert_eq!(y, &[1.0, 2.0, 3.0]);
            assert_eq!(gx, &[3.0, 3.0, 3.0]);
        }
    }

    #[test]
    fn the_current_group_is_scoped() {
        assert!(current().is_none());
        let mut ranks = ThreadGroup::new(1);
        let one: Arc<dyn Collective> = Arc::new(ranks.pop().unwrap());
        // A group of one rank is no group.
        with_group(one, || assert!(current().is_none()));
        assert!(current().is_none());
    }
}
