//! The choice of a convolution's kernel, made in one place.
//!
//! Every convolution (3-D, 2-D as a 3-D one with depth 1, transposed) is one of three linear
//! maps of the same [`Geometry`]: the forward map `x -> y`, its adjoint in the input
//! (`gy -> gx`, which is also the transposed convolution's forward) and the map to the weight
//! gradient (`(x, gy) -> gw`). [`forward_path`], [`backward_data_path`] and
//! [`backward_weight_path`] say which kernel runs each (every [`Path`] documents when it is
//! taken and why); [`conv_forward`], [`conv_backward_data`] and [`conv_backward_weight`] run it.

use super::geometry::Geometry;
use super::subpixel::Class;
use super::winograd::Oriented;
use super::{boxes, direct, im2col, isa, precision, subpixel, winograd};

/// A kernel for the forward map (and, but for `DirectBf16`, for the weight gradient).
#[derive(Clone, Debug)]
pub(crate) enum Path {
    /// Winograd F(4, 3) along the axis [`winograd::orient`] picks (3 taps along it, stride 1,
    /// plain, where its transforms save at least a quarter of the products), running the direct
    /// kernel on its components; with bf16 products when `bf16`.
    Winograd(Oriented, bool),
    /// The direct kernel with bf16 products and f32 sums: a bf16 scope on a CPU with
    /// AVX512-BF16, for a plain geometry.
    DirectBf16,
    /// The valid taps only: small grids with many channels (the CRP), where the direct
    /// kernel would spend most of its products on padding.
    Boxes,
    /// The direct implicit-GEMM kernel: a vector path (AVX-512 or AVX2) and enough channels
    /// to fill its register tiles ([`direct::applicable`]).
    Direct,
    /// The tiled im2col + GEMM: groups, few channels, or no vector path.
    Im2col,
}

/// A kernel for the adjoint in the input.
#[derive(Clone, Debug)]
pub(crate) enum AdjointPath {
    /// A stride-1 convolution's adjoint is the forward of the flipped kernel on the adjoint
    /// geometry (which takes its own [`forward_path`]).
    Flipped(Geometry),
    /// A strided one's, as stride-1 sub-pixel classes, each a forward convolution.
    SubPixel(Vec<Class>),
    /// The tiled col2im.
    Im2col,
}

/// The kernel of the forward map of `g`; `bf16` asks for bf16 products.
pub(crate) fn forward_path(g: &Geometry, bf16: bool) -> Path {
    if !direct::applicable(g) {
        return Path::Im2col;
    }
    let bf16 = bf16 && isa::bf16_available() && direct::plain(g);
    if let Some(o) = winograd::orient(g) {
        Path::Winograd(o, bf16)
    } else if bf16 {
        Path::DirectBf16
    } else if boxes::worth(g, direct::cost(g)) {
        Path::Boxes
    } else {
        Path::Direct
    }
}

/// The kernel of the weight gradient of `g`: the forward's f32 one (which takes bf16 products
/// itself, at any stride).
pub(crate) fn backward_weight_path(g: &Geometry) -> Path {
    match forward_path(g, false) {
        Path::DirectBf16 => Path::Direct,
        p => p,
    }
}

/// The kernel of the adjoint in the input of `g`.
pub(crate) fn backward_data_path(g: &Geometry) -> AdjointPath {
    if let Some(t) = direct::adjoint(g) {
        AdjointPath::Flipped(t)
    } else if let Some(classes) = subpixel::plan(g) {
        AdjointPath::SubPixel(classes)
    } else {
        AdjointPath::Im2col
    }
}

/// The forward map of `g` on `x` (n, cin, i...) and `w` (cout, cin/groups, k...), with bf16
/// products when `bf16` and the CPU has them.
pub(crate) fn forward(x: &[f32], w: &[f32], g: &Geometry, bf16: bool) -> Vec<f32> {
    match forward_path(g, bf16) {
        Path::Winograd(o, bf16) => winograd::forward(x, w, &o, bf16),
        Path::DirectBf16 => direct::forward_bf16(x, w, g),
        Path::Boxes => boxes::forward(x, w, g),
        Path::Direct => direct::forward_f32(x, w, g),
        Path::Im2col => im2col::forward(x, w, g),
    }
}

/// Forward convolution: `x` (n, cin, i...), `w` (cout, cin/groups, k...) -> `y` (n, cout, o...),
/// in the precision of the scope ([`super::with_precision`]).
pub fn conv_forward(x: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    forward(x, w, g, precision::bf16())
}

/// Adjoint of the forward convolution in its input: `gy` (n, cout, o...) -> `gx` (n, cin, i...),
/// in the precision of the scope.
pub fn conv_backward_data(gy: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    let bf16 = precision::bf16();
    match backward_data_path(g) {
        AdjointPath::Flipped(t) => forward(gy, &direct::flipped(w, g), &t, bf16),
        AdjointPath::SubPixel(classes) => {
            subpixel::backward_data(gy, w, g, &classes, |gy, v, t| forward(gy, v, t, bf16))
        }
        AdjointPath::Im2col => im2col::backward_data(gy, w, g),
    }
}

/// Weight gradient: `x` (n, cin, i...), `gy` (n, cout, o...) -> `gw` (cout, cin/groups, k...),
/// in the precision of the scope (bf16 products on the Winograd and direct paths where the CPU
/// has them).
pub fn conv_backward_weight(x: &[f32], gy: &[f32], g: &Geometry) -> Vec<f32> {
    let bf16 = precision::bf16() && isa::bf16_available();
    match backward_weight_path(g) {
        Path::Winograd(o, _) => winograd::backward_weight(x, gy, &o, bf16),
        Path::Boxes => boxes::backward_weight(x, gy, g),
        Path::Direct | Path::DirectBf16 => direct::backward_weight(x, gy, g, bf16),
        Path::Im2col => im2col::backward_weight(x, gy, g),
    }
}
