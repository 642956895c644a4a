//! The vector instructions the CPU kernels use, chosen at run time: the best the CPU has,
//! unless `MONOSCENE_ISA` (`avx512`, `avx2` or `generic`) asks for a lesser one, or a scope of
//! [`with_isa`] does on one thread. The binary itself targets the x86-64 baseline, so it runs
//! on any x86-64 CPU; the kernels compile each vector path with `#[target_feature]` and pick
//! one per call.
//!
//! - [`Isa::Avx512`]: AVX-512 F, BW, VL and DQ (and AVX512-BF16 where present, for `--bf16`);
//! - [`Isa::Avx2`]: AVX2 with FMA (Intel since Haswell, AMD since Zen);
//! - [`Isa::Generic`]: no vector kernels of ours: convolutions through im2col + GEMM (the GEMM
//!   crate still picks its own vector width), loops as the compiler vectorizes them for the
//!   baseline. This is the path of every other CPU (aarch64 included).
//! - [`Isa::Avx512Emulated`]: the AVX-512 path's kernels (their register tiles, 16 lanes, and
//!   AVX512-BF16's pair-dots) in portable code, on any CPU: slow, never picked by itself; the
//!   kernel tests run it so that every remainder and edge of the AVX-512 tiles runs on a CPU
//!   without AVX-512.

use std::cell::Cell;
use std::sync::OnceLock;

/// The environment variable that forces a path (for tests and benchmarks).
pub const ISA_ENV: &str = "MONOSCENE_ISA";

/// A family of vector kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Portable code only.
    Generic,
    /// AVX2 + FMA (256-bit vectors, 16 registers).
    Avx2,
    /// AVX-512F (512-bit vectors, 32 registers).
    Avx512,
    /// The AVX-512 kernels in portable 16-lane code (for tests; any CPU).
    Avx512Emulated,
}

/// A value of [`ISA_ENV`] (or of [`with_isa`]) that cannot be used.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum IsaError {
    /// Not one of the names.
    #[error("{ISA_ENV}={0:?} is not one of avx512, avx2, generic, avx512-emulated")]
    Unknown(String),
    /// The CPU lacks the instructions.
    #[error("{ISA_ENV}={0}: this CPU cannot run it (it has {1})")]
    Unsupported(&'static str, &'static str),
}

impl Isa {
    /// All paths, best first (the emulation last: it is never the best).
    pub const ALL: [Isa; 4] = [Isa::Avx512, Isa::Avx2, Isa::Generic, Isa::Avx512Emulated];

    /// The name `MONOSCENE_ISA` takes.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Generic => "generic",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Avx512Emulated => "avx512-emulated",
        }
    }

    /// Whether the path runs the AVX-512 kernels (natively or emulated): their register
    /// tiles and blocking.
    pub fn zmm(self) -> bool {
        matches!(self, Isa::Avx512 | Isa::Avx512Emulated)
    }

    /// Whether this CPU can run the path.
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                Isa::Generic | Isa::Avx512Emulated => true,
                Isa::Avx2 => {
                    std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                }
                // F with BW, VL and DQ (every AVX-512 CPU since Skylake-SP and Zen 4): the
                // compiled copies of the vectorized loops may use all four.
                Isa::Avx512 => {
                    std::arch::is_x86_feature_detected!("avx512f")
                        && std::arch::is_x86_feature_detected!("avx512bw")
                        && std::arch::is_x86_feature_detected!("avx512vl")
                        && std::arch::is_x86_feature_detected!("avx512dq")
                        && Isa::Avx2.supported()
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            matches!(self, Isa::Generic | Isa::Avx512Emulated)
        }
    }

    /// The best path this CPU runs.
    pub fn detected() -> Isa {
        Self::ALL
            .into_iter()
            .find(|i| i.supported())
            .unwrap_or(Isa::Generic)
    }

    /// The paths this CPU runs, best first (what the kernel tests iterate over).
    pub fn available() -> Vec<Isa> {
        Self::ALL.into_iter().filter(|i| i.supported()).collect()
    }

    /// The path of a name, if this CPU runs it.
    pub fn parse(name: &str) -> Result<Isa, IsaError> {
        let wanted = name.trim().to_ascii_lowercase();
        let isa = Self::ALL
            .into_iter()
            .find(|i| i.name() == wanted)
            .ok_or_else(|| IsaError::Unknown(name.chars().take(32).collect()))?;
        if isa.supported() {
            Ok(isa)
        } else {
            Err(IsaError::Unsupported(isa.name(), Self::detected().name()))
        }
    }

    /// The path [`ISA_ENV`] asks for (the detected one when it is unset or empty).
    pub fn from_env() -> Result<Isa, IsaError> {
        match std::env::var(ISA_ENV) {
            Ok(v) if !v.trim().is_empty() => Self::parse(&v),
            _ => Ok(Self::detected()),
        }
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

thread_local! {
    static SCOPED: Cell<Option<Isa>> = const { Cell::new(None) };
}

/// The process's default path: [`Isa::from_env`], read once. A value the CPU cannot run falls
/// back to the detected path here (programs check [`Isa::from_env`] first and refuse it: the
/// CLI and the benchmarks do).
fn process_default() -> Isa {
    static DEFAULT: OnceLock<Isa> = OnceLock::new();
    *DEFAULT.get_or_init(|| Isa::from_env().unwrap_or_else(|_| Isa::detected()))
}

/// The path the kernels called on this thread use.
pub fn isa() -> Isa {
    SCOPED.with(Cell::get).unwrap_or_else(process_default)
}

/// Runs `f` with this thread's kernels on `isa` (the previous setting comes back afterwards,
/// also when `f` panics); refuses a path the CPU cannot run.
///
/// ```
/// use monoscene_model::ops::{isa, with_isa, Isa};
/// let r = with_isa(Isa::Generic, || isa())?;
/// assert_eq!(r, Isa::Generic);
/// # Ok::<(), monoscene_model::ops::IsaError>(())
/// ```
pub fn with_isa<R>(isa: Isa, f: impl FnOnce() -> R) -> Result<R, IsaError> {
    if !isa.supported() {
        return Err(IsaError::Unsupported(isa.name(), Isa::detected().name()));
    }
    Ok(crate::scope::with(&SCOPED, Some(isa), f))
}

/// Whether `--bf16` products run on this thread's path (AVX-512 with AVX512-BF16); elsewhere
/// the bf16 precision computes in f32.
pub fn bf16_available() -> bool {
    match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512bf16"),
        Isa::Avx512Emulated => true,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_unsupported_paths_are_refused() {
        assert_eq!(Isa::parse("generic"), Ok(Isa::Generic));
        assert_eq!(Isa::parse(" AVX2 ").is_ok(), Isa::Avx2.supported());
        assert!(matches!(Isa::parse("sse9"), Err(IsaError::Unknown(_))));
        let long = "x".repeat(1000);
        let msg = Isa::parse(&long).unwrap_err().to_string();
        assert!(msg.len() < 120, "{msg}");
        for i in Isa::ALL {
            let r = Isa::parse(i.name());
            assert_eq!(r.is_ok(), i.supported(), "{i}");
            assert_eq!(with_isa(i, isa).is_ok(), i.supported(), "{i}");
        }
        assert!(Isa::available().contains(&Isa::detected()));
        assert!(Isa::available().contains(&Isa::Generic));
    }

    #[test]
    fn scoped_per_thread_and_restored() {
        let before = isa();
        with_isa(Isa::Generic, || {
            assert_eq!(isa(), Isa::Generic);
            assert!(!bf16_available());
            assert_eq!(std::thread::spawn(isa).join().unwrap(), before);
        })
        .unwrap();
        assert_eq!(isa(), before);
        let r = std::panic::catch_unwind(|| with_isa(Isa::Generic, || panic!("boom")));
        assert!(r.is_err());
        assert_eq!(isa(), before);
    }
}
