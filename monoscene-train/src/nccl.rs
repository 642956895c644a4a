//! The data-parallel group of GPU ranks: [`NcclGroup`], a [`Collective`] whose tensor
//! reductions (the gradients, synchronised batch norm's statistics) run through NCCL in GPU
//! memory, on the stream candle computes on. Everything else (host buffers, the settings'
//! broadcast, barriers) goes over the group that started the job, MPI's, which also carries
//! NCCL's unique id from rank 0 to the others.
//!
//! Faults: NCCL itself waits on a dead peer; the launcher (`mpirun`, `srun`) ends the job when
//! a rank exits, and the host group's watchdog ends a rank whose next MPI call waits too long.
//! [`Collective::spent`] counts NCCL's operations until they are queued on the stream.

use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::driver::DeviceRepr;
use candle_core::cuda_backend::cudarc::nccl::{Comm, Id, NcclType, ReduceOp};
use candle_core::cuda_backend::CudaDType;
use candle_core::{bail, CpuStorage, CudaStorage, CustomOp1, DType, Device, Layout, Shape, Tensor};
use monoscene_model::dist::{Collective, DistError, ThreadGroup};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// NCCL's communicator over the ranks of a host group, one GPU per rank.
pub struct NcclGroup {
    comm: Mutex<Comm>,
    device: Device,
    host: Arc<dyn Collective>,
    calls: AtomicU64,
    micros: AtomicU64,
}

// SAFETY: an NCCL communicator may be used from any thread, one call at a time: every call
// goes through the `comm` mutex.
unsafe impl Send for NcclGroup {}
// SAFETY: as above.
unsafe impl Sync for NcclGroup {}

fn nccl_error(what: &str, e: impl std::fmt::Debug) -> DistError {
    DistError::Transport(format!("NCCL {what}: {e:?}"))
}

impl NcclGroup {
    /// The communicator of `host`'s ranks, this one on `device` (a CUDA device): every rank
    /// calls it, and rank 0's unique id travels to the others over `host`.
    pub fn new(host: Arc<dyn Collective>, device: &Device) -> Result<Self, DistError> {
        let Device::Cuda(cuda) = device else {
            return Err(DistError::Transport(format!(
                "NCCL needs a CUDA device, not {}",
                monoscene_model::device::name(device)
            )));
        };
        let mut bytes = match host.rank() {
            0 => {
                let id = Id::new().map_err(|e| nccl_error("unique id", e.0))?;
                id.internal().iter().map(|&c| c as u8).collect()
            }
            _ => Vec::new(),
        };
        host.broadcast(0, &mut bytes)?;
        let mut internal = [0 as std::ffi::c_char; 128];
        if bytes.len() != internal.len() {
            return Err(DistError::Mismatch(format!(
                "rank 0 sent an NCCL id of {} bytes, not {}",
                bytes.len(),
                internal.len()
            )));
        }
        for (d, b) in internal.iter_mut().zip(&bytes) {
            *d = *b as std::ffi::c_char;
        }
        // NCCL takes the current device: this one's.
        cuda.cuda_stream()
            .context()
            .bind_to_thread()
            .map_err(|e| nccl_error("device", e))?;
        let comm = Comm::from_rank(
            cuda.cuda_stream(),
            host.rank(),
            host.size(),
            Id::uninit(internal),
        )
        .map_err(|e| nccl_error("communicator", e.0))?;
        let group = Self {
            comm: Mutex::new(comm),
            device: device.clone(),
            host,
            calls: AtomicU64::new(0),
            micros: AtomicU64::new(0),
        };
        // NCCL connects the ranks and allocates its buffers at the first collective of each
        // size class, outside the memory pool the tensors use: before the pool has grown to
        // a training step's peak, which it keeps.
        Tensor::zeros(1 << 22, DType::F32, device)
            .and_then(|t| group.all_reduce_tensor(&t))
            .and_then(|_| device.synchronize())
            .map_err(|e| nccl_error("first all-reduce", e))?;
        // The time spent communicating is the run's: the warm-up is not counted.
        group.calls.store(0, Ordering::Relaxed);
        group.micros.store(0, Ordering::Relaxed);
        Ok(group)
    }

    /// A group of this one rank on `device` (a one-GPU machine, no launcher).
    pub fn single(device: &Device) -> Result<Self, DistError> {
        let host = ThreadGroup::new(1)
            .pop()
            .ok_or_else(|| DistError::Transport("no rank".into()))?;
        Self::new(Arc::new(host), device)
    }
}

/// The op that sums a CUDA tensor over the ranks through NCCL, into a new buffer.
struct NcclSum<'a>(&'a NcclGroup);

impl NcclSum<'_> {
    fn sum<T>(&self, s: &CudaStorage, l: &Layout) -> candle_core::Result<CudaStorage>
    where
        T: NcclType + CudaDType + DeviceRepr,
    {
        let Some((start, end)) = l.contiguous_offsets() else {
            bail!("all-reduce: the tensor must be contiguous")
        };
        let src = s.as_cuda_slice::<T>()?.slice(start..end);
        // SAFETY: uninitialised device memory, all of which the all-reduce writes.
        let mut out = unsafe { s.device.alloc::<T>(end - start)? };
        let comm = self.0.comm.lock().unwrap_or_else(|e| e.into_inner());
        comm.all_reduce(&src, &mut out, &ReduceOp::Sum)
            .map_err(|e| candle_core::Error::wrap(nccl_error("all-reduce", e.0)))?;
        Ok(CudaStorage::wrap_cuda_slice(out, s.device.clone()))
    }
}

impl CustomOp1 for NcclSum<'_> {
    fn name(&self) -> &'static str {
        "nccl-all-reduce"
    }
    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        bail!("NCCL reduces CUDA tensors only")
    }
    fn cuda_fwd(&self, s: &CudaStorage, l: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
        let out = match s.dtype() {
            DType::F32 => self.sum::<f32>(s, l)?,
            DType::F64 => self.sum::<f64>(s, l)?,
            d => bail!("all-reduce of {d:?}: f32 or f64 only"),
        };
        Ok((out, l.shape().clone()))
    }
}

impl Collective for NcclGroup {
    fn rank(&self) -> usize {
        self.host.rank()
    }
    fn size(&self) -> usize {
        self.host.size()
    }
    fn all_reduce_f32(&self, buf: &mut [f32]) -> Result<(), DistError> {
        self.host.all_reduce_f32(buf)
    }
    fn all_reduce_f64(&self, buf: &mut [f64]) -> Result<(), DistError> {
        self.host.all_reduce_f64(buf)
    }
    fn broadcast(&self, root: usize, buf: &mut Vec<u8>) -> Result<(), DistError> {
        self.host.broadcast(root, buf)
    }
    fn barrier(&self) -> Result<(), DistError> {
        self.host.barrier()
    }
    fn spent(&self) -> Option<(u64, f64)> {
        let (calls, secs) = self.host.spent().unwrap_or((0, 0.0));
        let micros = self.micros.load(Ordering::Relaxed);
        Some((
            calls + self.calls.load(Ordering::Relaxed),
            secs + micros as f64 * 1e-6,
        ))
    }
    fn all_reduce_tensor(&self, t: &Tensor) -> candle_core::Result<Tensor> {
        if !t.device().is_cuda() {
            return monoscene_model::dist::host_all_reduce(self, t);
        }
        if !t.device().same_device(&self.device) {
            bail!(
                "all-reduce of a tensor on {}: this rank's NCCL communicator is on {}",
                monoscene_model::device::name(t.device()),
                monoscene_model::device::name(&self.device)
            )
        }
        let t0 = Instant::now();
        let out = t.contiguous()?.apply_op1_no_bwd(&NcclSum(self))?;
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.micros
            .fetch_add(t0.elapsed().as_micros() as u64, Ordering::Relaxed);
        Ok(out)
    }
}
