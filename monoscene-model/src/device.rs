//! The compute device a user names (`--device`, `device=`): `cpu`, `cuda` (the first GPU) or
//! `cuda:N`. CUDA needs a build with the `cuda` feature and a GPU at run time; asking for it
//! otherwise is an error that says which of the two is missing.

use candle_core::Device;

/// A device that cannot be used.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DeviceError {
    /// Not one of the names.
    #[error("unknown device {0:?}: expected cpu, cuda or cuda:N")]
    Unknown(String),
    /// CUDA asked for in a build without it.
    #[error("device {0}: this build has no CUDA support (build it with `--features cuda`)")]
    NotBuilt(String),
    /// CUDA built in, but the GPU cannot be opened (no GPU, no driver, a wrong index).
    #[error("device {spec}: no such CUDA device here ({why})")]
    Unavailable {
        /// The device asked for.
        spec: String,
        /// The driver's reason, its first line.
        why: String,
    },
}

/// The CUDA ordinal of a name (`cuda` is 0), `None` for `cpu`.
fn ordinal(spec: &str) -> Result<Option<usize>, DeviceError> {
    let unknown = || DeviceError::Unknown(spec.chars().take(32).collect());
    match spec.trim().to_ascii_lowercase().as_str() {
        "cpu" => Ok(None),
        "cuda" | "gpu" => Ok(Some(0)),
        s => match s.strip_prefix("cuda:") {
            // At most four digits: no machine has more GPUs than that.
            Some(n) if (1..=4).contains(&n.len()) && n.bytes().all(|b| b.is_ascii_digit()) => {
                n.parse().map(Some).map_err(|_| unknown())
            }
            _ => Err(unknown()),
        },
    }
}

/// The device of a name: `cpu`, `cuda` or `cuda:N`.
///
/// ```
/// use monoscene_model::device::{parse, DeviceError};
/// assert!(parse("cpu")?.is_cpu());
/// assert!(matches!(parse("tpu"), Err(DeviceError::Unknown(_))));
/// # Ok::<(), DeviceError>(())
/// ```
pub fn parse(spec: &str) -> Result<Device, DeviceError> {
    let Some(n) = ordinal(spec)? else {
        return Ok(Device::Cpu);
    };
    let name = format!("cuda:{n}");
    if !cfg!(feature = "cuda") {
        return Err(DeviceError::NotBuilt(name));
    }
    // One stream for every thread: candle's default, each thread's own default stream,
    // leaves a tensor made on one thread (a loader's batch, weights loaded before a compute
    // pool takes over) unordered against its use on another.
    let device = Device::new_cuda_with_stream(n).map_err(|e| DeviceError::Unavailable {
        spec: name,
        why: crate::error::prefix(e.to_string().lines().next().unwrap_or("")),
    })?;
    #[cfg(feature = "cuda")]
    if let Device::Cuda(d) = &device {
        pool::keep_freed_memory(d);
    }
    Ok(device)
}

/// The most device memory the tensors of this process held at once, in bytes: on CUDA the
/// high watermark of the stream-ordered pool candle allocates from (as PyTorch's
/// `max_memory_allocated`, it leaves out the context and the libraries' own memory); `None` on
/// the CPU, or where the GPU has no such pool.
pub fn peak_memory(device: &Device) -> Option<u64> {
    match device {
        #[cfg(feature = "cuda")]
        Device::Cuda(d) => pool::used_high(d),
        _ => None,
    }
}

#[cfg(feature = "cuda")]
mod pool {
    use candle_core::cuda_backend::cudarc::driver::sys;
    use candle_core::CudaDevice;

    /// The pool `cuMemAllocAsync` takes candle's allocations from.
    fn current(d: &CudaDevice) -> Option<sys::CUmemoryPool> {
        let stream = d.cuda_stream();
        let ctx = stream.context();
        if !ctx.has_async_alloc() {
            return None;
        }
        let mut pool = std::ptr::null_mut();
        // SAFETY: the device handle is the context's own; the pool is written on success.
        unsafe { sys::cuDeviceGetMemPool(&mut pool, ctx.cu_device()) }
            .result()
            .ok()?;
        Some(pool)
    }

    /// Freed memory stays in the pool for the next tensors, as PyTorch's caching allocator
    /// keeps it: by default the pool hands it back at every synchronisation and maps it
    /// again on the next allocation. And the one stream the ops run on needs no CUDA events,
    /// which cudarc would otherwise record around every launch and allocation.
    pub(super) fn keep_freed_memory(d: &CudaDevice) {
        // SAFETY: every candle op, cuDNN and NCCL call on this device runs on its one stream
        // (`parse` made it), whichever thread issues it: no slice crosses streams.
        unsafe { d.disable_event_tracking() };
        if let Some(pool) = current(d) {
            let mut keep = u64::MAX;
            // SAFETY: the attribute's value is a cuuint64_t. Failing leaves the default.
            let _ = unsafe {
                sys::cuMemPoolSetAttribute(
                    pool,
                    sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RELEASE_THRESHOLD,
                    (&mut keep as *mut u64).cast(),
                )
            };
        }
    }

    pub(super) fn used_high(d: &CudaDevice) -> Option<u64> {
        let pool = current(d)?;
        let mut bytes = 0u64;
        // SAFETY: the attribute's value is a cuuint64_t.
        unsafe {
            sys::cuMemPoolGetAttribute(
                pool,
                sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_USED_MEM_HIGH,
                (&mut bytes as *mut u64).cast(),
            )
        }
        .result()
        .ok()?;
        Some(bytes)
    }
}

/// The CUDA devices this process sees (0 in a build without CUDA, or with no driver).
pub fn cuda_count() -> usize {
    #[cfg(feature = "cuda")]
    {
        use candle_core::cuda_backend::cudarc::driver::CudaContext;
        CudaContext::device_count().map_or(0, |n| n.max(0) as usize)
    }
    #[cfg(not(feature = "cuda"))]
    0
}

/// The name [`parse`] takes for `device` (`cpu`, `cuda:N`, `metal:N`).
pub fn name(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_errors_say_what_is_missing() {
        assert_eq!(ordinal("cpu"), Ok(None));
        assert_eq!(ordinal(" CUDA "), Ok(Some(0)));
        assert_eq!(ordinal("cuda:3"), Ok(Some(3)));
        for bad in [
            "",
            "cuda:",
            "cuda:-1",
            "cuda:x",
            "cuda:12345",
            "metal",
            "cpu:0",
        ] {
            assert!(
                matches!(ordinal(bad), Err(DeviceError::Unknown(_))),
                "{bad:?}"
            );
        }
        let long = "x".repeat(10_000);
        let e = parse(&long).unwrap_err().to_string();
        assert!(e.len() < 100, "the error quotes a short prefix: {e}");
        assert_eq!(name(&parse("cpu").unwrap()), "cpu");
        assert_eq!(peak_memory(&Device::Cpu), None);
        match parse("cuda:1") {
            Err(DeviceError::NotBuilt(n)) => assert!(!cfg!(feature = "cuda") && n == "cuda:1"),
            Err(DeviceError::Unavailable { spec, .. }) => assert_eq!(spec, "cuda:1"),
            Ok(d) => assert_eq!(name(&d), "cuda:1"),
            Err(e) => panic!("{e}"),
        }
    }
}
