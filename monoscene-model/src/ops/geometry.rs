//! The geometry of one convolution, shared by every kernel and by the choice between them.

/// The geometry of one convolution, input side `i` and output side `o` per spatial axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Geometry {
    /// Batch size.
    pub n: usize,
    /// Input channels of the (forward) convolution.
    pub cin: usize,
    /// Output channels of the (forward) convolution.
    pub cout: usize,
    /// Groups.
    pub groups: usize,
    /// Input spatial size (D, H, W).
    pub i: [usize; 3],
    /// Output spatial size (D, H, W).
    pub o: [usize; 3],
    /// Kernel size.
    pub k: [usize; 3],
    /// Stride.
    pub s: [usize; 3],
    /// Dilation.
    pub d: [usize; 3],
    /// Padding before the first element on each axis (the padding after is implied by `o`).
    pub p: [usize; 3],
}

impl Geometry {
    /// Output size of a convolution with padding `lo` before and `hi` after, or `None` when the
    /// padded input is smaller than the dilated kernel.
    pub fn out_size(i: usize, k: usize, s: usize, d: usize, lo: usize, hi: usize) -> Option<usize> {
        let span = d * (k - 1) + 1;
        let padded = i + lo + hi;
        (padded >= span && s > 0).then(|| (padded - span) / s + 1)
    }

    /// Taps of the kernel.
    pub(crate) fn ksize(&self) -> usize {
        self.k[0] * self.k[1] * self.k[2]
    }
    /// Input positions per channel.
    pub(crate) fn isize(&self) -> usize {
        self.i[0] * self.i[1] * self.i[2]
    }
    /// Output positions per channel.
    pub(crate) fn osize(&self) -> usize {
        self.o[0] * self.o[1] * self.o[2]
    }
}
