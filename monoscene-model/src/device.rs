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
    Device::new_cuda(n).map_err(|e| DeviceError::Unavailable {
        spec: name,
        why: crate::error::prefix(e.to_string().lines().next().unwrap_or("")),
    })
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
        match parse("cuda:1") {
            Err(DeviceError::NotBuilt(n)) => assert!(!cfg!(feature = "cuda") && n == "cuda:1"),
            Err(DeviceError::Unavailable { spec, .. }) => assert_eq!(spec, "cuda:1"),
            Ok(d) => assert_eq!(name(&d), "cuda:1"),
            Err(e) => panic!("{e}"),
        }
    }
}
