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
//! - LayerNorm(d) (Ba et al. 2016): per token, over its d features, y = (x − μ)/√(σ² + ε)·γ + β,
//!   biased variance, ε = 1e-5; on a [`Seq`] the features are the channels and each (b, t) a token.
//! - GELU (Hendrycks & Gimpel 2016), the exact form PyTorch's `gelu("none")` computes:
//!   x·½(1 + erf(x/√2)).
//! - The sinusoidal step embedding of Diffusion Policy (`SinusoidalPosEmb`): for width d, h = d/2,
//!   fᵢ = exp(−i·ln(10⁴)/(h − 1)) and emb(k) = [sin(k·fᵢ) ‖ cos(k·fᵢ)], sin first, in f32.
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

/// GELU(x) = x·½(1 + erf(x/√2)), erf in f64 (`libm`: std has no erf).
#[inline]
pub fn gelu(x: f32) -> f32 {
    let x = x as f64;
    (0.5 * x * (1.0 + libm::erf(x * std::f64::consts::FRAC_1_SQRT_2))) as f32
}

/// Diffusion Policy's `SinusoidalPosEmb` of width d: the frequencies, computed as PyTorch does
/// (exp(arange(h)·−scale) in f32).
#[derive(Debug, Clone)]
pub struct SinusoidalPosEmb {
    freqs: Vec<f32>,
}

impl SinusoidalPosEmb {
    /// For an even width `dim` ≥ 4 (the callers' configs check it).
    pub fn new(dim: usize) -> Self {
        let half = dim / 2;
        let scale = (10000f64).ln() / (half.max(2) - 1) as f64;
        Self { freqs: (0..half).map(|i| (i as f32 * (-scale) as f32).exp()).collect() }
    }

    /// The width d.
    pub fn dim(&self) -> usize {
        2 * self.freqs.len()
    }

    /// # Shapes
    /// steps (B,) → (B, d) row-major.
    pub fn forward(&self, steps: &[f32]) -> Vec<f32> {
        let (d, h) = (self.dim(), self.freqs.len());
        let mut emb = vec![0.0f32; steps.len() * d];
        for (b, &k) in steps.iter().enumerate() {
            for (i, f) in self.freqs.iter().enumerate() {
                let arg = k * f;
                emb[b * d + i] = arg.sin();
                emb[b * d + h + i] = arg.cos();
            }
        }
        emb
    }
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

    /// From a weight (out × in, row-major) and a bias already taken: a slice of a packed
    /// parameter such as attention's `in_proj_weight`.
    pub fn from_parts(w: &[f32], bias: &[f32], cin: usize, cout: usize, opt: PackOptions) -> Self {
        Self { w: PackedMatrix::pack(w, cout, cin, Some(bias), opt.precision, opt.keep_plain) }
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

    /// The same layer on every token of a sequence (the features are the channels).
    ///
    /// # Shapes
    /// (in, B, T) → (out, B, T).
    pub fn forward_seq(&self, x: &Seq, exec: &Exec) -> Seq {
        debug_assert_eq!(x.c, self.w.cols());
        let mut y = Seq::zeros(self.w.rows(), x.b, x.t);
        self.w.matmul(&x.data, x.b * x.t, &mut y.data, exec);
        y
    }
}

/// `LayerNorm` with PyTorch's affine parameters `weight` (γ) and `bias` (β), ε = 1e-5.
#[derive(Debug)]
pub struct LayerNorm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl LayerNorm {
    /// Loads `{name}.weight` and `{name}.bias` of a LayerNorm over `features`.
    pub fn load(ws: &mut Weights, name: &str, features: usize) -> Result<Self> {
        Ok(Self { gamma: ws.take(&format!("{name}.weight"), &[features])?, beta: ws.take(&format!("{name}.bias"), &[features])? })
    }

    /// Normalizes each token over its features (the channels), then applies `act`.
    ///
    /// # Shapes
    /// (d, B, T) → (d, B, T).
    pub fn forward(&self, x: &Seq, act: Activation) -> Seq {
        let (d, n) = (x.c, x.b * x.t);
        debug_assert_eq!(d, self.gamma.len());
        // Per token, mean and biased variance in f64, two passes over the channel-major rows.
        let mut mean = vec![0.0f64; n];
        for row in x.data.chunks_exact(n) {
            mean.iter_mut().zip(row).for_each(|(m, &v)| *m += v as f64);
        }
        mean.iter_mut().for_each(|m| *m /= d as f64);
        let mut var = vec![0.0f64; n];
        for row in x.data.chunks_exact(n) {
            var.iter_mut().zip(row).zip(&mean).for_each(|((s, &v), m)| *s += (v as f64 - m).powi(2));
        }
        let rstd: Vec<f32> = var.iter().map(|s| (1.0 / (s / d as f64 + 1e-5).sqrt()) as f32).collect();
        let mean: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
        let mut y = Seq::zeros(d, x.b, x.t);
        for (c, (out, row)) in y.data.chunks_exact_mut(n).zip(x.data.chunks_exact(n)).enumerate() {
            let (g, b) = (self.gamma[c], self.beta[c]);
            for ((o, &v), (m, r)) in out.iter_mut().zip(row).zip(mean.iter().zip(&rstd)) {
                let z = (v - m) * r * g + b;
                *o = match act {
                    Activation::Relu => z.max(0.0),
                    Activation::Mish => mish(z),
                    Activation::None => z,
                };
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
    fn gelu_and_layer_norm_match_their_definitions() {
        // GELU at a few points against erf's known values: erf(1/√2) = 0.682689492…
        assert!((gelu(1.0) - 0.841_344_75).abs() < 1e-6);
        assert!((gelu(-1.0) + 0.158_655_25).abs() < 1e-6);
        assert_eq!(gelu(0.0), 0.0);
        // LayerNorm over 3 features of 2 tokens.
        let mut ws = Weights::default();
        ws.insert("ln.weight", vec![3], vec![1.0, 2.0, 0.5]);
        ws.insert("ln.bias", vec![3], vec![0.0, 1.0, -1.0]);
        let ln = LayerNorm::load(&mut ws, "ln", 3).unwrap();
        // Tokens (1, 2, 3) and (−1, 0, 4), channel-major.
        let x = Seq { c: 3, b: 1, t: 2, data: vec![1.0, -1.0, 2.0, 0.0, 3.0, 4.0] };
        let y = ln.forward(&x, Activation::None);
        for (tok, vals) in [(0usize, [1.0f64, 2.0, 3.0]), (1, [-1.0, 0.0, 4.0])] {
            let m = vals.iter().sum::<f64>() / 3.0;
            let v = vals.iter().map(|a| (a - m).powi(2)).sum::<f64>() / 3.0;
            for (c, (g, b)) in [(1.0, 0.0), (2.0, 1.0), (0.5, -1.0)].iter().enumerate() {
                let want = (vals[c] - m) / (v + 1e-5).sqrt() * g + b;
                assert!((y.data[c * 2 + tok] as f64 - want).abs() < 1e-5, "token {tok} channel {c}");
            }
        }
    }

    #[test]
    fn mish_matches_its_definition() {
        for &x in &[-30.0f32, -5.0, -1.0, -1e-3, 0.0, 0.5, 1.0, 3.0, 19.9, 20.1, 50.0] {
            let want = x as f64 * ((x as f64).exp().ln_1p()).tanh();
            let got = mish(x) as f64;
            assert!((got - want).abs() <= 1e-6 * want.abs().max(1e-6), "mish({x}) = {got}, want {want}");
        }
    }
}
