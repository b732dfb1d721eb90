//! The 2-D layers of the image encoder, each one packed matrix product
//! ([`crate::kernels::gemm`]) or a plain pass. Parameter names and layouts are PyTorch's: Conv2d
//! `weight` (out, in, k, k), BatchNorm2d `weight`, `bias`, `running_mean`, `running_var`.
//!
//! Activations are [`Maps`]: (C, N, H, W) channel-major, the layout a convolution over the whole
//! batch produces when the weights (C_out × C_in·k·k) multiply the unfolded input
//! (C_in·k·k × N·H_out·W_out). Seen as a [`Seq`] with T = H·W, GroupNorm is the 1-D one.
//!
//! - Conv2d(in, out, k, s, p): y[o, n, i, j] = Σ_{c, a, b} W[o, c, a, b]·x[c, n, s·i + a − p, s·j + b − p]
//!   (zero outside), no bias (torchvision's ResNet convolutions have none);
//! - MaxPool2d(3, 2, 1): the maximum over each 3×3 window, padding ignored (−∞);
//! - BatchNorm2d in eval mode: y = (x − μ)/√(σ² + ε)·γ + β, ε = 1e-5, as one affine per channel.
use crate::error::{Result, RuntimeError};
use rayon::prelude::*;

use crate::kernels::gemm::{Backend, Exec, PackedMatrix, COLUMN_BLOCK};
use crate::layers::PackOptions;
use crate::tensor::Seq;
use crate::weights::Weights;

/// A batch of feature maps, (C, N, H, W) channel-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Maps {
    pub h: usize,
    pub w: usize,
    /// (C, N, H·W).
    pub seq: Seq,
}

impl Maps {
    /// From PyTorch's (N, C, H, W) row-major layout.
    pub fn from_nchw(x: &[f32], n: usize, c: usize, h: usize, w: usize) -> Self {
        let hw = h * w;
        let mut seq = Seq::zeros(c, n, hw);
        for ni in 0..n {
            for ci in 0..c {
                seq.data[(ci * n + ni) * hw..(ci * n + ni + 1) * hw].copy_from_slice(&x[(ni * c + ci) * hw..(ni * c + ci + 1) * hw]);
            }
        }
        Self { h, w, seq }
    }

    pub fn channels(&self) -> usize {
        self.seq.c
    }

    /// The (n, c) plane, H·W values.
    pub fn plane(&self, c: usize, n: usize) -> &[f32] {
        let hw = self.h * self.w;
        &self.seq.data[(c * self.seq.b + n) * hw..(c * self.seq.b + n + 1) * hw]
    }
}

/// `Conv2d` without bias, PyTorch's `weight` (out, in, k, k).
#[derive(Debug)]
pub struct Conv2d {
    w: PackedMatrix,
    cin: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

impl Conv2d {
    /// Loads `{name}.weight` (and `{name}.bias` when `bias`).
    #[allow(clippy::too_many_arguments)]
    pub fn load(ws: &mut Weights, name: &str, cin: usize, cout: usize, k: usize, stride: usize, pad: usize, bias: bool, opt: PackOptions) -> Result<Self> {
        let w = ws.take(&format!("{name}.weight"), &[cout, cin, k, k])?;
        let b = if bias { Some(ws.take(&format!("{name}.bias"), &[cout])?) } else { None };
        Ok(Self { w: PackedMatrix::pack(&w, cout, cin * k * k, b.as_deref(), opt.precision, opt.keep_plain), cin, k, stride, pad })
    }

    /// # Shapes
    /// (in, N, H, W) → (out, N, (H + 2p − k)/s + 1, (W + 2p − k)/s + 1).
    pub fn forward(&self, x: &Maps, exec: &Exec) -> Maps {
        debug_assert_eq!(x.channels(), self.cin);
        let (k, s, p) = (self.k, self.stride, self.pad);
        let n_img = x.seq.b;
        let (ho, wo) = ((x.h + 2 * p - k) / s + 1, (x.w + 2 * p - k) / s + 1);
        let cols = n_img * ho * wo;
        let mut y = Seq::zeros(self.w.rows(), n_img, ho * wo);
        if k == 1 && s == 1 && p == 0 {
            self.w.matmul(&x.seq.data, cols, &mut y.data, exec);
            return Maps { h: ho, w: wo, seq: y };
        }
        if cols <= COLUMN_BLOCK || exec.backend != Backend::Native {
            // Unfold: col[(c·k + a)·k + b, (n·H_o + i)·W_o + j] = x[c, n, s·i + a − p, s·j + b − p].
            let kk = self.cin * k * k;
            let mut col = vec![0.0f32; kk * cols];
            for j in 0..cols {
                for (r, v) in self.unfold_column(x, j, ho, wo).enumerate() {
                    col[r * cols + j] = v;
                }
            }
            self.w.matmul(&col, cols, &mut y.data, exec);
            return Maps { h: ho, w: wo, seq: y };
        }
        // The unfolding written straight into the kernels' column blocks ([block][C_in·k·k][NR]),
        // one block per task: no unfolded copy to repack, and the unfolding runs on every core.
        let kk = self.cin * k * k;
        let mut packed = vec![0.0f32; cols.div_ceil(COLUMN_BLOCK) * kk * COLUMN_BLOCK];
        let (s, p) = (self.stride as isize, self.pad as isize);
        let fill = |(blk, block): (usize, &mut [f32])| {
            // Each column's image and top-left input corner.
            let mut at = [(0usize, 0isize, 0isize); COLUMN_BLOCK];
            let w = COLUMN_BLOCK.min(cols - blk * COLUMN_BLOCK);
            for (j, a) in at.iter_mut().enumerate().take(w) {
                let col = blk * COLUMN_BLOCK + j;
                let rest = col % (ho * wo);
                *a = (col / (ho * wo), (rest / wo) as isize * s - p, (rest % wo) as isize * s - p);
            }
            let (hh, ww) = (x.h as isize, x.w as isize);
            for c in 0..self.cin {
                let planes: [&[f32]; COLUMN_BLOCK] = std::array::from_fn(|j| x.plane(c, at[j].0));
                for a in 0..k {
                    for b in 0..k {
                        let dst = &mut block[((c * k + a) * k + b) * COLUMN_BLOCK..][..w];
                        for (j, d) in dst.iter_mut().enumerate() {
                            let (_, y0, x0) = at[j];
                            let (yi, xj) = (y0 + a as isize, x0 + b as isize);
                            if yi >= 0 && yi < hh && xj >= 0 && xj < ww {
                                *d = planes[j][(yi * ww + xj) as usize];
                            }
                        }
                    }
                }
            }
        };
        if exec.threads() > 1 {
            exec.install(|| packed.par_chunks_mut(kk * COLUMN_BLOCK).enumerate().for_each(fill));
        } else {
            packed.chunks_mut(kk * COLUMN_BLOCK).enumerate().for_each(fill);
        }
        self.w.matmul_packed_columns(&packed, cols, &mut y.data, exec);
        Maps { h: ho, w: wo, seq: y }
    }
}

impl Conv2d {
    /// Column `col` = (n·H_o + i)·W_o + j of the unfolded input: for each (c, a, b) in order,
    /// x[c, n, s·i + a − p, s·j + b − p], zero outside the image.
    fn unfold_column<'a>(&'a self, x: &'a Maps, col: usize, ho: usize, wo: usize) -> impl Iterator<Item = f32> + 'a {
        let (k, s, p) = (self.k, self.stride, self.pad);
        let (n, rest) = (col / (ho * wo), col % (ho * wo));
        let (i, j) = (rest / wo, rest % wo);
        (0..self.cin).flat_map(move |c| {
            let plane = x.plane(c, n);
            (0..k).flat_map(move |a| {
                let yi = (s * i + a) as isize - p as isize;
                (0..k).map(move |b| {
                    let xj = (s * j + b) as isize - p as isize;
                    if yi >= 0 && (yi as usize) < x.h && xj >= 0 && (xj as usize) < x.w {
                        plane[yi as usize * x.w + xj as usize]
                    } else {
                        0.0
                    }
                })
            })
        })
    }
}

/// MaxPool2d(kernel 3, stride 2, padding 1), as torchvision's ResNet stem.
///
/// # Shapes
/// (C, N, H, W) → (C, N, ⌊(H − 1)/2⌋ + 1, ⌊(W − 1)/2⌋ + 1).
pub fn max_pool_3x3_s2(x: &Maps) -> Maps {
    let (ho, wo) = ((x.h + 2 - 3) / 2 + 1, (x.w + 2 - 3) / 2 + 1);
    let (c, n) = (x.seq.c, x.seq.b);
    let mut y = Seq::zeros(c, n, ho * wo);
    for ci in 0..c {
        for ni in 0..n {
            let src = x.plane(ci, ni);
            let dst = &mut y.data[(ci * n + ni) * ho * wo..][..ho * wo];
            for i in 0..ho {
                for j in 0..wo {
                    let mut m = f32::NEG_INFINITY;
                    for a in 0..3 {
                        let yi = (2 * i + a) as isize - 1;
                        if yi < 0 || yi as usize >= x.h {
                            continue;
                        }
                        for b in 0..3 {
                            let xj = (2 * j + b) as isize - 1;
                            if xj >= 0 && (xj as usize) < x.w {
                                m = m.max(src[yi as usize * x.w + xj as usize]);
                            }
                        }
                    }
                    dst[i * wo + j] = m;
                }
            }
        }
    }
    Maps { h: ho, w: wo, seq: y }
}

/// `BatchNorm2d` in eval mode, folded into one affine map per channel at load.
#[derive(Debug)]
pub struct BatchNorm2d {
    scale: Vec<f32>,
    shift: Vec<f32>,
}

impl BatchNorm2d {
    /// Loads `{name}.{weight, bias, running_mean, running_var}` (and takes
    /// `num_batches_tracked`, which eval mode does not use).
    pub fn load(ws: &mut Weights, name: &str, c: usize) -> Result<Self> {
        let get = |ws: &mut Weights, k: &str| ws.take(&format!("{name}.{k}"), &[c]);
        let (gamma, beta, mean, var) = (get(ws, "weight")?, get(ws, "bias")?, get(ws, "running_mean")?, get(ws, "running_var")?);
        let nbt = format!("{name}.num_batches_tracked");
        if ws.contains(&nbt) {
            ws.take(&nbt, &[])?;
        }
        if let Some(i) = var.iter().position(|v| v.is_nan() || *v < 0.0) {
            return Err(RuntimeError::Config { key: format!("{name}.running_var"), message: format!("channel {i} has variance {}", var[i]) });
        }
        let scale: Vec<f32> = gamma.iter().zip(&var).map(|(g, v)| g / (v + 1e-5).sqrt()).collect();
        let shift = beta.iter().zip(&mean).zip(&scale).map(|((b, m), s)| b - m * s).collect();
        Ok(Self { scale, shift })
    }

    /// # Shapes
    /// (C, N, H, W) in place.
    pub fn forward_inplace(&self, x: &mut Maps, relu: bool) {
        let per = x.seq.b * x.h * x.w;
        for (c, chunk) in x.seq.data.chunks_exact_mut(per).enumerate() {
            let (a, b) = (self.scale[c], self.shift[c]);
            chunk.iter_mut().for_each(|v| *v = if relu { (*v * a + b).max(0.0) } else { *v * a + b });
        }
    }
}
