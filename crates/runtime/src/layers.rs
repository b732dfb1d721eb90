//! The layers of the 1-D networks, each reduced to one packed matrix product
//! ([`crate::kernels::gemm`]) and a few elementwise passes. Parameter names and weight layouts are
//! PyTorch's: Conv1d `weight` (out, in, k), ConvTranspose1d `weight` (in, out, k), Linear
//! `weight` (out, in), GroupNorm `weight`/`bias` (C,).
//!
//! - Conv1d(in, out, k, stride s, padding p): y[o, b, τ] = bias[o] + Σ_{c,j} W[o, c, j]·x[c, b, sτ + j − p]
//!   (zero outside), computed as W (out × in·k) times the unfolded input (in·k × B·T_out).
//! - ConvTranspose1d(in, out, k, s, p): y[o, b, τ'] = bias[o] + Σ_{c, τ, j: sτ − p + j = τ'} W[c, o, j]·x[c, b, τ],
//!   computed as Wᵀ ((out·k) × in) times x, then the k shifted products summed into place.
//! - GroupNorm(G, C) (Wu & He 2018): per batch item and group of C/G channels, over the group's
//!   channels and time, y = (x − μ)/√(σ² + ε)·γ + β with the biased variance and ε = 1e-5.
//! - Mish (Misra 2019): x·tanh(softplus(x)) = x·n/(n + 2) with n = eˣ(eˣ + 2), one exponential;
//!   x itself above 20, where tanh(softplus(x)) rounds to 1 in f32 (PyTorch's softplus threshold).
use crate::error::Result;
use crate::kernels::gemm::{Exec, PackedMatrix, Precision};
use crate::tensor::Seq;
use crate::weights::Weights;

/// How weights are packed at load time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PackOptions {
    /// The storage of the large matrices (convolutions and linears).
    pub precision: Precision,
    /// Keep an f32 copy for the `gemm` crate backend.
    pub keep_plain: bool,
}

impl Default for PackOptions {
    fn default() -> Self {
        Self { precision: Precision::F32, keep_plain: false }
    }
}

/// Mish(x) = x·tanh(softplus(x)).
#[inline]
pub fn mish(x: f32) -> f32 {
    if x > 20.0 {
        return x;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    x * n / (n + 2.0)
}

/// The activation fused after a norm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    None,
    Mish,
    Relu,
}

/// Mish applied in place.
pub fn mish_inplace(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = mish(*x));
}

/// `Conv1d` with PyTorch's parameters `weight` (out, in, k) and `bias` (out,).
#[derive(Debug)]
pub struct Conv1d {
    w: PackedMatrix,
    cin: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

impl Conv1d {
    /// Loads `{name}.weight` and `{name}.bias`.
    #[allow(clippy::too_many_arguments)]
    pub fn load(ws: &mut Weights, name: &str, cin: usize, cout: usize, k: usize, stride: usize, pad: usize, opt: PackOptions) -> Result<Self> {
        let w = ws.take(&format!("{name}.weight"), &[cout, cin, k])?;
        let b = ws.take(&format!("{name}.bias"), &[cout])?;
        // (out, in, k) row-major is already the (out × in·k) matrix of the unfolded product.
        Ok(Self { w: PackedMatrix::pack(&w, cout, cin * k, Some(&b), opt.precision, opt.keep_plain), cin, k, stride, pad })
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.w.rows()
    }

    /// # Shapes
    /// (in, B, T) → (out, B, (T + 2p − k)/s + 1).
    pub fn forward(&self, x: &Seq, exec: &Exec) -> Seq {
        debug_assert_eq!(x.c, self.cin);
        let (k, s, p) = (self.k, self.stride, self.pad);
        let t_out = (x.t + 2 * p - k) / s + 1;
        let n = x.b * t_out;
        let mut y = Seq::zeros(self.w.rows(), x.b, t_out);
        if k == 1 && s == 1 && p == 0 {
            self.w.matmul(&x.data, n, &mut y.data, exec);
            return y;
        }
        // Unfold: col[(c·k + j), (b·T_out + τ)] = x[c, b, sτ + j − p].
        let mut col = vec![0.0f32; self.cin * k * n];
        for c in 0..self.cin {
            for b in 0..x.b {
                let src = x.row(c, b);
                for j in 0..k {
                    let dst = &mut col[(c * k + j) * n + b * t_out..(c * k + j) * n + (b + 1) * t_out];
                    for (tau, d) in dst.iter_mut().enumerate() {
                        let ti = (s * tau + j) as isize - p as isize;
                        if ti >= 0 && (ti as usize) < x.t {
                            *d = src[ti as usize];
                        }
                    }
                }
            }
        }
        self.w.matmul(&col, n, &mut y.data, exec);
        y
    }
}

/// `ConvTranspose1d` with PyTorch's parameters `weight` (in, out, k) and `bias` (out,).
#[derive(Debug)]
pub struct ConvTranspose1d {
    /// Wᵀ as ((out·k) × in): row o·k + j holds W[:, o, j].
    w: PackedMatrix,
    bias: Vec<f32>,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
}

impl ConvTranspose1d {
    /// Loads `{name}.weight` and `{name}.bias`.
    #[allow(clippy::too_many_arguments)]
    pub fn load(ws: &mut Weights, name: &str, cin: usize, cout: usize, k: usize, stride: usize, pad: usize, opt: PackOptions) -> Result<Self> {
        let w = ws.take(&format!("{name}.weight"), &[cin, cout, k])?;
        let bias = ws.take(&format!("{name}.bias"), &[cout])?;
        let mut wt = vec![0.0f32; cout * k * cin];
        for c in 0..cin {
            for o in 0..cout {
                for j in 0..k {
                    wt[(o * k + j) * cin + c] = w[(c * cout + o) * k + j];
                }
            }
        }
        Ok(Self { w: PackedMatrix::pack(&wt, cout * k, cin, None, opt.precision, opt.keep_plain), bias, cout, k, stride, pad })
    }

    /// # Shapes
    /// (in, B, T) → (out, B, (T − 1)·s − 2p + k).
    pub fn forward(&self, x: &Seq, exec: &Exec) -> Seq {
        let (k, s, p) = (self.k, self.stride, self.pad);
        let n = x.b * x.t;
        let mut prod = vec![0.0f32; self.cout * k * n];
        self.w.matmul(&x.data, n, &mut prod, exec);
        let t_out = (x.t - 1) * s + k - 2 * p;
        let mut y = Seq::zeros(self.cout, x.b, t_out);
        for o in 0..self.cout {
            for b in 0..x.b {
                let dst = &mut y.data[(o * x.b + b) * t_out..(o * x.b + b + 1) * t_out];
                dst.iter_mut().for_each(|v| *v = self.bias[o]);
                for j in 0..k {
                    let src = &prod[(o * k + j) * n + b * x.t..(o * k + j) * n + (b + 1) * x.t];
                    for (tau, &v) in src.iter().enumerate() {
                        let to = (s * tau + j) as isize - p as isize;
                        if to >= 0 && (to as usize) < t_out {
                            dst[to as usize] += v;
                        }
                    }
                }
            }
        }
        y
    }
}

/// `Linear` with PyTorch's parameters `weight` (out, in) and `bias` (out,).
#[derive(Debug)]
pub struct Linear {
    w: PackedMatrix,
}

impl Linear {
    /// Loads `{name}.weight` and `{name}.bias`.
    pub fn load(ws: &mut Weights, name: &str, cin: usize, cout: usize, opt: PackOptions) -> Result<Self> {
        let w = ws.take(&format!("{name}.weight"), &[cout, cin])?;
        let b = ws.take(&format!("{name}.bias"), &[cout])?;
        Ok(Self { w: PackedMatrix::pack(&w, cout, cin, Some(&b), opt.precision, opt.keep_plain) })
    }

    /// Output features.
    pub fn out_features(&self) -> usize {
        self.w.rows()
    }

    /// # Shapes
    /// x (B, in) row-major → (B, out) row-major.
    pub fn forward(&self, x: &[f32], b: usize, exec: &Exec) -> Vec<f32> {
        let cin = self.w.cols();
        let mut xt = vec![0.0f32; cin * b];
        for bi in 0..b {
            for i in 0..cin {
                xt[i * b + bi] = x[bi * cin + i];
            }
        }
        let cout = self.w.rows();
        let mut yt = vec![0.0f32; cout * b];
        self.w.matmul(&xt, b, &mut yt, exec);
        let mut y = vec![0.0f32; b * cout];
        for o in 0..cout {
            for bi in 0..b {
                y[bi * cout + o] = yt[o * b + bi];
            }
        }
        y
    }
}

/// `GroupNorm` with PyTorch's affine parameters `weight` (γ) and `bias` (β), ε = 1e-5.
#[derive(Debug)]
pub struct GroupNorm {
    groups: usize,
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl GroupNorm {
    /// Loads `{name}.weight` and `{name}.bias` of a GroupNorm over `channels` in `groups`.
    pub fn load(ws: &mut Weights, name: &str, groups: usize, channels: usize) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            return Err(crate::error::RuntimeError::Config {
                key: name.to_string(),
                message: format!("GroupNorm of {channels} channels in {groups} groups"),
            });
        }
        Ok(Self { groups, gamma: ws.take(&format!("{name}.weight"), &[channels])?, beta: ws.take(&format!("{name}.bias"), &[channels])? })
    }

    /// Normalizes in place, then applies `act` (Mish: the fused Conv1dBlock tail; ReLU: the
    /// ResNet's).
    ///
    /// # Shapes
    /// (C, B, T) in place (T = H·W for feature maps).
    pub fn forward_inplace(&self, x: &mut Seq, act: Activation) {
        let (bn, t) = (x.b, x.t);
        let per = x.c / self.groups;
        for b in 0..bn {
            for g in 0..self.groups {
                let rows = (g * per..(g + 1) * per).map(|c| (c * bn + b) * t);
                // Mean and biased variance in f64 (two passes): libtorch accumulates in f32 with
                // Welford; both agree to well under the parity tolerance.
                let (mut sum, mut count) = (0.0f64, 0usize);
                for i in rows.clone() {
                    sum += x.data[i..i + t].iter().map(|&v| v as f64).sum::<f64>();
                    count += t;
                }
                let mean = sum / count as f64;
                let mut var = 0.0f64;
                for i in rows.clone() {
                    var += x.data[i..i + t].iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>();
                }
                let rstd = 1.0 / (var / count as f64 + 1e-5).sqrt();
                for (c, i) in (g * per..(g + 1) * per).zip(rows) {
                    let a = (rstd as f32) * self.gamma[c];
                    let bb = self.beta[c] - (mean as f32) * a;
                    let row = &mut x.data[i..i + t];
                    match act {
                        Activation::Mish => row.iter_mut().for_each(|v| *v = mish(*v * a + bb)),
                        Activation::Relu => row.iter_mut().for_each(|v| *v = (*v * a + bb).max(0.0)),
                        Activation::None => row.iter_mut().for_each(|v| *v = *v * a + bb),
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mish_matches_its_definition() {
        for &x in &[-30.0f32, -5.0, -1.0, -1e-3, 0.0, 0.5, 1.0, 3.0, 19.9, 20.1, 50.0] {
            let want = x as f64 * ((x as f64).exp().ln_1p()).tanh();
            let got = mish(x) as f64;
            assert!((got - want).abs() <= 1e-6 * want.abs().max(1e-6), "mish({x}) = {got}, want {want}");
        }
    }
}
