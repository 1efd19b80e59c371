//! Shapes, strides and the fused epilogue shared by all kernels.

use crate::Activation;

/// An NHWC activation tensor view: `n` images of `h x w` pixels with `c` channels each.
///
/// Element `(b, y, x, ch)` lives at `((b * h + y) * w + x) * stride + ch` of the slice the
/// kernel is given. `stride >= c`; a larger stride views a channel slice of a wider tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Nhwc {
    /// Images in the batch.
    pub n: usize,
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
    /// Channels in this view.
    pub c: usize,
    /// Elements between two consecutive pixels (>= `c`).
    pub stride: usize,
}

impl Nhwc {
    /// A dense view (`stride == c`).
    pub fn dense(n: usize, h: usize, w: usize, c: usize) -> Nhwc {
        Nhwc {
            n,
            h,
            w,
            c,
            stride: c,
        }
    }

    /// Number of pixels over the whole batch.
    pub fn pixels(&self) -> usize {
        self.n * self.h * self.w
    }

    /// The smallest slice length that holds this view.
    pub fn min_len(&self) -> usize {
        match self.pixels() {
            0 => 0,
            p => (p - 1) * self.stride + self.c,
        }
    }

    /// Panics (an engine bug, never outside data) when `len` cannot hold this view.
    #[inline]
    pub fn check(&self, len: usize, what: &str) {
        assert!(
            self.stride >= self.c,
            "{what}: stride {} < channels {}",
            self.stride,
            self.c
        );
        assert!(
            len >= self.min_len(),
            "{what}: slice of {len} elements too short for {self:?}"
        );
    }
}

/// Geometry of a 2-D convolution or pooling window (PyTorch semantics: symmetric zero
/// padding, output size `(in + 2 * pad - dil * (k - 1) - 1) / stride + 1`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeom {
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Vertical stride.
    pub sh: usize,
    /// Horizontal stride.
    pub sw: usize,
    /// Rows of zero padding above and below.
    pub ph: usize,
    /// Columns of zero padding left and right.
    pub pw: usize,
    /// Vertical dilation.
    pub dh: usize,
    /// Horizontal dilation.
    pub dw: usize,
}

impl ConvGeom {
    /// A square kernel with the same stride and padding in both directions, no dilation.
    pub fn square(k: usize, stride: usize, pad: usize) -> ConvGeom {
        ConvGeom {
            kh: k,
            kw: k,
            sh: stride,
            sw: stride,
            ph: pad,
            pw: pad,
            dh: 1,
            dw: 1,
        }
    }

    /// Output size `(oh, ow)` for an `h x w` input, or `None` when the window does not fit.
    pub fn output_size(&self, h: usize, w: usize) -> Option<(usize, usize)> {
        let span_h = self.dh.checked_mul(self.kh.checked_sub(1)?)? + 1;
        let span_w = self.dw.checked_mul(self.kw.checked_sub(1)?)? + 1;
        let ih = h.checked_add(2 * self.ph)?;
        let iw = w.checked_add(2 * self.pw)?;
        if self.sh == 0 || self.sw == 0 || ih < span_h || iw < span_w {
            return None;
        }
        Some(((ih - span_h) / self.sh + 1, (iw - span_w) / self.sw + 1))
    }
}

/// What a kernel does to each accumulator before storing it, in one pass over the
/// output: `y = act(acc + bias[ch] + residual)`.
#[derive(Clone, Copy, Debug)]
pub struct Epilogue<'a> {
    /// Per-output-channel bias (length = output channels), or none.
    pub bias: Option<&'a [f32]>,
    /// Activation applied last.
    pub act: Activation,
    /// A tensor of the output's shape added before the activation (residual connection),
    /// with its own pixel stride.
    pub residual: Option<(&'a [f32], usize)>,
}

impl<'a> Epilogue<'a> {
    /// Bias and activation only.
    pub fn new(bias: Option<&'a [f32]>, act: Activation) -> Epilogue<'a> {
        Epilogue {
            bias,
            act,
            residual: None,
        }
    }

    /// Nothing: store the raw accumulator.
    pub fn none() -> Epilogue<'static> {
        Epilogue {
            bias: None,
            act: Activation::None,
            residual: None,
        }
    }

    /// Applies bias, residual (pixel `p`) and activation to a row of accumulators for
    /// output channels `ch0..ch0 + acc.len()` of pixel `p`.
    #[inline]
    pub fn apply_row(&self, acc: &mut [f32], p: usize, ch0: usize) {
        let len = acc.len();
        if let Some(b) = self.bias {
            for (a, &bv) in acc.iter_mut().zip(&b[ch0..ch0 + len]) {
                *a += bv;
            }
        }
        if let Some((r, rs)) = self.residual {
            let base = p * rs + ch0;
            for (a, &rv) in acc.iter_mut().zip(&r[base..base + len]) {
                *a += rv;
            }
        }
        self.act.apply_slice(acc);
    }
}

/// Values of one channel block's tap in a block-major packing: 64 bytes of `W` (16 f32
/// values, 32 halves), the widest register.
#[inline(always)]
pub(crate) const fn wblock<W>() -> usize {
    64 / std::mem::size_of::<W>()
}

/// Index of channel `ch`'s tap 0 in a block-major packing of `taps` taps (tap `t` is
/// `t * wblock::<W>()` values further).
#[inline(always)]
pub(crate) const fn block_major_at<W>(ch: usize, taps: usize) -> usize {
    let b = wblock::<W>();
    (ch / b * taps) * b + ch % b
}

/// Packs per-channel weights block-major, `[cpad / B][taps][B]` with
/// `B = wblock::<W>()` and `cpad = c` rounded up to `B` (zeros in the padding), so one
/// register's weights for consecutive taps sit 64 bytes apart, a constant displacement
/// in an unrolled tap loop: a tap-major `[tap][cpad]` packing puts each tap at a
/// runtime multiple of `cpad`, one offset register per tap, spilled on AVX2's 16.
/// `value(ch, t)` is channel `ch`'s tap `t`; returns `(cpad, data)`.
pub(crate) fn pack_block_major<W: Copy>(
    c: usize,
    taps: usize,
    zero: W,
    value: impl Fn(usize, usize) -> W,
) -> (usize, Vec<W>) {
    let b = wblock::<W>();
    let cpad = c.div_ceil(b) * b;
    let mut data = vec![zero; taps * cpad];
    for ch in 0..c {
        for t in 0..taps {
            data[block_major_at::<W>(ch, taps) + t * b] = value(ch, t);
        }
    }
    (cpad, data)
}
