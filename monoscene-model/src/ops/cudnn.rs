//! The convolutions' CUDA method: cuDNN's N-d convolution on 5-D descriptors (4-D for 2-D
//! convolutions), its three maps (forward, data gradient, filter gradient) behind the three
//! kinds of `conv::ConvOp`.
//!
//! f32 runs with FMA math only (no TF32: f32 products, though cuDNN may still pick an FFT or
//! Winograd algorithm, whose rounding differs from a direct sum's); [`TF32_ENV`] allows TF32
//! tensor cores, as PyTorch's default `torch.backends.cudnn.allow_tf32 = True` does. bf16 and
//! f16 use tensor cores with f32 accumulation.

use super::geometry::Geometry;
use candle_core::backend::BackendStorage;
use candle_core::cuda_backend::cudarc::cudnn::{
    self as cudnn, sys, ConvBackwardData, ConvBackwardFilter, ConvForward, Cudnn, CudnnDataType,
};
use candle_core::cuda_backend::cudarc::driver::{CudaSlice, CudaView, DeviceRepr, ValidAsZeroBits};
use candle_core::cuda_backend::{CudaDType, CudaDevice, DeviceId};
use candle_core::{bail, CudaStorage, DType, Layout, Result, WithDType};
use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

/// The environment variable that lets f32 convolutions use TF32 tensor cores (`1`).
pub const TF32_ENV: &str = "MONOSCENE_TF32";

/// The environment variable bounding one convolution's cuDNN workspace, MiB (default 1024):
/// an algorithm cuDNN's heuristics prefer that needs more gives way to one that needs little.
pub const WORKSPACE_ENV: &str = "MONOSCENE_CUDNN_WORKSPACE_MB";

fn workspace_cap() -> usize {
    static CAP: OnceLock<usize> = OnceLock::new();
    *CAP.get_or_init(|| {
        let mb = std::env::var(WORKSPACE_ENV)
            .ok()
            .and_then(|v| v.trim().parse::<usize>().ok())
            .unwrap_or(1024);
        mb.saturating_mul(1 << 20)
    })
}

/// What a choice of [`launch`] is for: a device, a geometry, a dtype (the math mode follows
/// from the dtype and [`TF32_ENV`], fixed for the process).
type Key = (DeviceId, Geometry, DType);

/// Each key's chosen algorithm and its workspace in bytes.
type Chosen<A> = RefCell<HashMap<Key, (A, usize)>>;

thread_local! {
    // cuDNN's heuristics and workspace queries cost more host time than many of this
    // network's launches take: asked once per geometry, as PyTorch caches its choices.
    static FORWARD: Chosen<sys::cudnnConvolutionFwdAlgo_t> = RefCell::default();
    static DATA: Chosen<sys::cudnnConvolutionBwdDataAlgo_t> = RefCell::default();
    static FILTER: Chosen<sys::cudnnConvolutionBwdFilterAlgo_t> = RefCell::default();
}

/// Runs a map with the algorithm chosen for `key` (in `cache`), or on first use chooses it:
/// cuDNN's preferred one (`pick`), then `fallbacks` (ones most geometries take), those whose
/// workspace is within [`WORKSPACE_ENV`]'s bound first; the first that runs is kept. cuDNN's
/// legacy heuristics may prefer one that refuses the geometry when launched.
fn launch<A: Copy + PartialEq + std::fmt::Debug + 'static>(
    cache: &'static std::thread::LocalKey<Chosen<A>>,
    key: Key,
    dev: &CudaDevice,
    pick: impl FnOnce() -> std::result::Result<A, cudnn::CudnnError>,
    fallbacks: &[A],
    size: impl Fn(A) -> std::result::Result<usize, cudnn::CudnnError>,
    mut run: impl FnMut(A, Option<&mut CudaSlice<u8>>) -> std::result::Result<(), cudnn::CudnnError>,
) -> Result<()> {
    // SAFETY: uninitialised device memory: the workspace is cuDNN's scratch.
    let workspace = |bytes: usize| (bytes > 0).then(|| unsafe { dev.alloc::<u8>(bytes) });
    let mut refused = Vec::new();
    if let Some((algo, bytes)) = cache.with(|c| c.borrow().get(&key).copied()) {
        match workspace(bytes).transpose() {
            Ok(mut ws) => match run(algo, ws.as_mut()) {
                Ok(()) => return Ok(()),
                Err(e) => refused.push(format!("{algo:?} (chosen before): {e:?}")),
            },
            Err(_) => refused.push(format!(
                "{algo:?} (chosen before): no memory for {bytes} bytes"
            )),
        }
        // What ran once may not now (memory taken since): the choice is made again.
        cache.with(|c| c.borrow_mut().remove(&key));
    }
    let mut order: Vec<A> = match pick() {
        Ok(best) => vec![best],
        Err(e) => {
            refused.push(format!("cuDNN's heuristics: {e:?}"));
            Vec::new()
        }
    };
    for &f in fallbacks {
        if !order.contains(&f) {
            order.push(f);
        }
    }
    let sized = order
        .into_iter()
        .filter_map(|a| size(a).ok().map(|b| (a, b)));
    let (within, over): (Vec<_>, Vec<_>) = sized.partition(|&(_, b)| b <= workspace_cap());
    for (algo, bytes) in within.into_iter().chain(over) {
        // A workspace that does not fit in memory: the next algorithm may need less.
        let Ok(mut ws) = workspace(bytes).transpose() else {
            refused.push(format!(
                "{algo:?}: no memory for {bytes} bytes of workspace"
            ));
            continue;
        };
        match run(algo, ws.as_mut()) {
            Ok(()) => {
                cache.with(|c| c.borrow_mut().insert(key, (algo, bytes)));
                return Ok(());
            }
            Err(e) => refused.push(format!("{algo:?}: {e:?}")),
        }
    }
    bail!(
        "conv: cuDNN ran no algorithm for {key:?} ({}=0 composes the convolutions from \
         candle ops instead): {}",
        super::path::CUDNN_ENV,
        refused.join("; ")
    )
}

/// The contiguous operand `(s, l)` as a view of its values; copied into a buffer of its own
/// (kept in `copy`) where it does not start on a 16-byte boundary, as some of cuDNN's kernels
/// need: the parts of a checkpointed region's flattened outputs start anywhere.
fn aligned<'a, T: CudaDType + DeviceRepr>(
    (s, l): (&'a CudaStorage, &Layout),
    copy: &'a mut Option<CudaSlice<T>>,
) -> Result<CudaView<'a, T>> {
    let (offset, len) = (l.start_offset(), l.shape().elem_count());
    let buffer = s.as_cuda_slice::<T>()?;
    let part = offset
        .checked_add(len)
        .and_then(|end| buffer.try_slice(offset..end))
        .ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "conv: an operand of {len} values from {offset} in a buffer of {}",
                buffer.len()
            ))
        })?;
    if (offset * std::mem::size_of::<T>()).is_multiple_of(16) {
        return Ok(part);
    }
    let dev = s.device();
    // SAFETY: uninitialised device memory, all of which the copy writes.
    let mut fresh = unsafe { dev.alloc::<T>(len)? };
    dev.cuda_stream()
        .memcpy_dtod(&part, &mut fresh)
        .map_err(candle_core::Error::wrap)?;
    Ok(copy.insert(fresh).slice(..))
}

/// Which of a convolution's linear maps runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Map {
    /// (x, w) -> y.
    Forward,
    /// (gy, w) -> gx.
    Data,
    /// (x, gy) -> gw.
    Filter,
}

thread_local! {
    // cuDNN handles are neither Send nor Sync: one per thread and device, as candle keeps its own.
    static HANDLES: RefCell<HashMap<DeviceId, Arc<Cudnn>>> = RefCell::new(HashMap::new());
}

fn handle(dev: &CudaDevice) -> Result<Arc<Cudnn>> {
    HANDLES.with(|h| {
        if let Some(c) = h.borrow().get(&dev.id()) {
            return Ok(c.clone());
        }
        let c = Cudnn::new(dev.cuda_stream()).map_err(candle_core::Error::wrap)?;
        h.borrow_mut().insert(dev.id(), c.clone());
        Ok(c)
    })
}

fn tf32() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| std::env::var(TF32_ENV).is_ok_and(|v| v == "1"))
}

/// Dims as cuDNN's `int`s; cuDNN also bounds every tensor to 2^31 elements.
fn ints(dims: &[usize]) -> Result<Vec<i32>> {
    let count = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if count.is_none_or(|c| c > i32::MAX as usize) {
        bail!("conv: a tensor of shape {dims:?} is too large for cuDNN")
    }
    Ok(dims.iter().map(|&d| d as i32).collect())
}

/// Row-major strides of packed `dims`.
fn packed(dims: &[i32]) -> Vec<i32> {
    let mut s = vec![1; dims.len()];
    for a in (0..dims.len().saturating_sub(1)).rev() {
        s[a] = s[a + 1] * dims[a + 1];
    }
    s
}

/// The map `map` of the convolution `g` on the contiguous operands `a` and `b` (as the map's
/// CPU kernel takes them), in their dtype.
pub(crate) fn run(
    map: Map,
    g: &Geometry,
    (a, la): (&CudaStorage, &Layout),
    (b, lb): (&CudaStorage, &Layout),
) -> Result<CudaStorage> {
    if !la.is_contiguous() || !lb.is_contiguous() {
        bail!("conv: cuDNN operands must be contiguous")
    }
    if a.dtype() != b.dtype() {
        bail!("conv: operands of {:?} and {:?}", a.dtype(), b.dtype())
    }
    match a.dtype() {
        DType::F32 => typed::<f32>(map, g, (a, la), (b, lb)),
        DType::BF16 => typed::<half::bf16>(map, g, (a, la), (b, lb)),
        DType::F16 => typed::<half::f16>(map, g, (a, la), (b, lb)),
        d => bail!("conv: cuDNN takes f32, bf16 or f16, not {d:?}"),
    }
}

fn typed<T>(
    map: Map,
    g: &Geometry,
    (a, la): (&CudaStorage, &Layout),
    (b, lb): (&CudaStorage, &Layout),
) -> Result<CudaStorage>
where
    T: CudnnDataType + CudaDType + DeviceRepr + ValidAsZeroBits + WithDType,
{
    let dev = a.device();
    let out_count = match map {
        Map::Forward => g.n * g.cout * g.osize(),
        Map::Data => g.n * g.cin * g.isize(),
        Map::Filter => g.cout * (g.cin / g.groups) * g.ksize(),
    };
    // An empty batch or map, which cuDNN refuses: an empty output, or a zero weight gradient.
    if [g.n, g.cin, g.cout, g.isize(), g.osize()].contains(&0) {
        let out = dev.alloc_zeros::<T>(out_count)?;
        return Ok(CudaStorage::wrap_cuda_slice(out, dev.clone()));
    }
    let cudnn = handle(dev)?;
    let e = candle_core::Error::wrap;
    // A 2-D convolution (depth 1, nothing along it) on 4-D descriptors: cuDNN reaches its
    // tuned 2-D kernels (depthwise among them) only through those.
    let planar = g.i[0] == 1 && g.o[0] == 1 && g.k[0] == 1 && g.p[0] == 0 && g.s[0] == 1;
    let axes = if planar { 1..3 } else { 0..3 };
    let nd = |lead: [usize; 2], sp: [usize; 3]| -> Result<Vec<i32>> {
        ints(&[&lead[..], &sp[axes.clone()]].concat())
    };
    let (xd, yd) = (nd([g.n, g.cin], g.i)?, nd([g.n, g.cout], g.o)?);
    let wd = nd([g.cout, g.cin / g.groups], g.k)?;
    let x = cudnn.create_nd_tensor::<T>(&xd, &packed(&xd)).map_err(e)?;
    let y = cudnn.create_nd_tensor::<T>(&yd, &packed(&yd)).map_err(e)?;
    let w = cudnn
        .create_nd_filter::<T>(sys::cudnnTensorFormat_t::CUDNN_TENSOR_NCHW, &wd)
        .map_err(e)?;
    let mut conv = cudnn
        .create_convnd::<f32>(
            &ints(&g.p[axes.clone()])?,
            &ints(&g.s[axes.clone()])?,
            &ints(&g.d[axes.clone()])?,
            sys::cudnnConvolutionMode_t::CUDNN_CROSS_CORRELATION,
        )
        .map_err(e)?;
    conv.set_group_count(g.groups as i32).map_err(e)?;
    let math = match T::DTYPE {
        DType::F32 if !tf32() => sys::cudnnMathType_t::CUDNN_FMA_MATH,
        DType::F32 => sys::cudnnMathType_t::CUDNN_DEFAULT_MATH,
        _ => sys::cudnnMathType_t::CUDNN_TENSOR_OP_MATH,
    };
    conv.set_math_type(math).map_err(e)?;

    let (mut copy_a, mut copy_b) = (None, None);
    let (sa, sb) = (
        aligned::<T>((a, la), &mut copy_a)?,
        aligned::<T>((b, lb), &mut copy_b)?,
    );
    // SAFETY: uninitialised device memory; every launch below writes all of it (beta = 0).
    let mut out: CudaSlice<T> = unsafe { dev.alloc(out_count)? };
    let scale = (T::from_f64(1.0), T::from_f64(0.0));
    let key = (dev.id(), *g, T::DTYPE);
    use sys::cudnnConvolutionBwdDataAlgo_t as D;
    use sys::cudnnConvolutionBwdFilterAlgo_t as F;
    use sys::cudnnConvolutionFwdAlgo_t as Y;
    // SAFETY: the descriptors above describe the packed buffers handed to each launch (the
    // geometry was checked against the operands' shapes by the op), all of dtype `T`.
    unsafe {
        match map {
            Map::Forward => {
                let op = ConvForward {
                    conv: &conv,
                    x: &x,
                    w: &w,
                    y: &y,
                };
                launch(
                    &FORWARD,
                    key,
                    dev,
                    || op.pick_algorithm(),
                    &[
                        Y::CUDNN_CONVOLUTION_FWD_ALGO_IMPLICIT_PRECOMP_GEMM,
                        Y::CUDNN_CONVOLUTION_FWD_ALGO_IMPLICIT_GEMM,
                        Y::CUDNN_CONVOLUTION_FWD_ALGO_GEMM,
                    ],
                    |a| op.get_workspace_size(a),
                    |algo, ws| op.launch(algo, ws, scale, &sa, &sb, &mut out),
                )?;
            }
            Map::Data => {
                let op = ConvBackwardData {
                    conv: &conv,
                    dx: &x,
                    w: &w,
                    dy: &y,
                };
                launch(
                    &DATA,
                    key,
                    dev,
                    || op.pick_algorithm(),
                    &[
                        D::CUDNN_CONVOLUTION_BWD_DATA_ALGO_1,
                        D::CUDNN_CONVOLUTION_BWD_DATA_ALGO_0,
                    ],
                    |a| op.get_workspace_size(a),
                    |algo, ws| op.launch(algo, ws, scale, &mut out, &sb, &sa),
                )?;
            }
            Map::Filter => {
                let op = ConvBackwardFilter {
                    conv: &conv,
                    x: &x,
                    dw: &w,
                    dy: &y,
                };
                launch(
                    &FILTER,
                    key,
                    dev,
                    || op.pick_algorithm(),
                    &[
                        F::CUDNN_CONVOLUTION_BWD_FILTER_ALGO_1,
                        F::CUDNN_CONVOLUTION_BWD_FILTER_ALGO_0,
                        F::CUDNN_CONVOLUTION_BWD_FILTER_ALGO_3,
                    ],
                    |a| op.get_workspace_size(a),
                    |algo, ws| op.launch(algo, ws, scale, &sa, &mut out, &sb),
                )?;
            }
        }
    }
    Ok(CudaStorage::wrap_cuda_slice(out, dev.clone()))
}
