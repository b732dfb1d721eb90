//! Multi-head attention and pre-norm Transformer layers (Vaswani et al., "Attention Is All You
//! Need", 2017), with `torch.nn`'s parameter names, as `TransformerForDiffusion` uses them
//! (`batch_first=True`, `norm_first=True`, GELU, feed-forward width 4·d).
//!
//! - `MultiheadAttention(d, h)`: with the packed `in_proj_weight` (3d, d) = [W_q; W_k; W_v] and
//!   `in_proj_bias` (3d), heads of width d_h = d/h,
//!   `Attn(x, m) = out_proj(concat_h softmax(Q_h K_hᵀ / √d_h + M) V_h)`, Q = x W_qᵀ + b_q and
//!   K, V = m W_{k,v}ᵀ + b_{k,v}; the additive mask M holds 0 (attend) or −∞ (masked). Dropout
//!   on the attention weights.
//! - Feed-forward: `linear2(drop(GELU(linear1(x))))`, GELU the exact erf form.
//! - `TransformerEncoderLayer` (pre-norm): x ← x + drop(SA(norm1(x))); x ← x + drop(FF(norm2(x))).
//! - `TransformerDecoderLayer` (pre-norm): x ← x + drop(SA(norm1(x), tgt_mask));
//!   x ← x + drop(CA(norm2(x), memory, memory_mask)); x ← x + drop(FF(norm3(x))).
//!
//! Every dropout uses the layer's one rate and is active only when `train` is true.
//! Initialisation is `TransformerForDiffusion`'s (GPT-style): Linear and `in_proj` weights
//! ~ N(0, 0.02), biases 0, LayerNorm γ = 1, β = 0.
use super::layers::{LayerNorm, Linear};
use super::NnError;
use tch::nn::{Init, Path};
use tch::Tensor;

/// N(0, 0.02), the init of every weight matrix in `TransformerForDiffusion`.
pub(crate) const GPT_INIT: Init = Init::Randn { mean: 0.0, stdev: 0.02 };

/// A Linear layer with `TransformerForDiffusion`'s init: weight ~ N(0, 0.02), bias 0.
pub(crate) fn gpt_linear(p: &Path, in_dim: i64, out_dim: i64) -> Result<Linear, NnError> {
    Linear::with_init(p, in_dim, out_dim, GPT_INIT, Init::Const(0.0))
}

/// Dropout with rate `p`, active only in training (a no-op otherwise or when p = 0).
pub(crate) fn dropout(xs: Tensor, p: f64, train: bool) -> Result<Tensor, NnError> {
    if train && p > 0.0 {
        Ok(xs.f_dropout(p, true)?)
    } else {
        Ok(xs)
    }
}

/// `torch.nn.MultiheadAttention(d, h, dropout, batch_first=True)` with packed q/k/v projections.
#[derive(Debug)]
pub struct MultiheadAttention {
    /// (3d, d): W_q, W_k, W_v stacked in that order.
    pub in_proj_weight: Tensor,
    /// (3d,).
    pub in_proj_bias: Tensor,
    /// Linear(d, d) (`out_proj`).
    pub out_proj: Linear,
    n_emb: i64,
    n_head: i64,
    p_drop: f64,
}

impl MultiheadAttention {
    /// Creates `in_proj_weight`, `in_proj_bias` and `out_proj.*` under `p`; d must be divisible by h.
    pub fn new(p: &Path, n_emb: i64, n_head: i64, p_drop: f64) -> Result<Self, NnError> {
        if n_emb <= 0 || n_head <= 0 || n_emb % n_head != 0 {
            return Err(NnError::Config(format!("attention width {n_emb} must be a positive multiple of the head count {n_head}")));
        }
        Ok(Self {
            in_proj_weight: p.f_var("in_proj_weight", &[3 * n_emb, n_emb], GPT_INIT)?,
            in_proj_bias: p.f_zeros("in_proj_bias", &[3 * n_emb])?,
            out_proj: gpt_linear(&(p / "out_proj"), n_emb, n_emb)?,
            n_emb,
            n_head,
            p_drop,
        })
    }

    /// (B, L, d) → (B, h, L, d_h).
    fn heads(&self, x: Tensor) -> Result<Tensor, NnError> {
        let s = x.size();
        Ok(x.f_reshape([s[0], s[1], self.n_head, self.n_emb / self.n_head])?.f_transpose(1, 2)?)
    }

    /// Attention of `query` over `memory` (self-attention when `memory` is `None`).
    ///
    /// # Shapes
    /// - `query`: (B, T, d); `memory`: (B, S, d) (S = T for self-attention);
    /// - `mask`: additive, (T, S), broadcast over batch and heads;
    /// - returns (B, T, d).
    pub fn forward_t(&self, query: &Tensor, memory: Option<&Tensor>, mask: Option<&Tensor>, train: bool) -> Result<Tensor, NnError> {
        let d = self.n_emb;
        let (q, k, v) = match memory {
            None => {
                let qkv = query.f_linear(&self.in_proj_weight, Some(&self.in_proj_bias))?.f_chunk(3, -1)?;
                let [q, k, v]: [Tensor; 3] = qkv.try_into().map_err(|_| NnError::Config("internal: q/k/v split".into()))?;
                (q, k, v)
            }
            Some(m) => {
                let q = query.f_linear(&self.in_proj_weight.f_narrow(0, 0, d)?, Some(&self.in_proj_bias.f_narrow(0, 0, d)?))?;
                let kv = m
                    .f_linear(&self.in_proj_weight.f_narrow(0, d, 2 * d)?, Some(&self.in_proj_bias.f_narrow(0, d, 2 * d)?))?
                    .f_chunk(2, -1)?;
                let [k, v]: [Tensor; 2] = kv.try_into().map_err(|_| NnError::Config("internal: k/v split".into()))?;
                (q, k, v)
            }
        };
        let (q, k, v) = (self.heads(q)?, self.heads(k)?, self.heads(v)?);
        let p = if train { self.p_drop } else { 0.0 };
        let y = Tensor::f_scaled_dot_product_attention(&q, &k, &v, mask, p, false, None, false)?;
        let s = query.size();
        let y = y.f_transpose(1, 2)?.f_reshape([s[0], s[1], d])?;
        self.out_proj.forward(&y)
    }
}

/// The feed-forward block `linear2(drop(GELU(linear1(x))))` of a Transformer layer.
#[derive(Debug)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
}

impl FeedForward {
    fn new(p: &Path, n_emb: i64) -> Result<Self, NnError> {
        Ok(Self { linear1: gpt_linear(&(p / "linear1"), n_emb, 4 * n_emb)?, linear2: gpt_linear(&(p / "linear2"), 4 * n_emb, n_emb)? })
    }

    fn forward_t(&self, x: &Tensor, p: f64, train: bool) -> Result<Tensor, NnError> {
        let h = dropout(self.linear1.forward(x)?.f_gelu("none")?, p, train)?;
        self.linear2.forward(&h)
    }
}

/// `x + drop(f(x))`, the residual connection around each pre-norm sub-block.
fn residual(x: &Tensor, branch: Tensor, p: f64, train: bool) -> Result<Tensor, NnError> {
    Ok(x.f_add(&dropout(branch, p, train)?)?)
}

/// `torch.nn.TransformerEncoderLayer(d, h, 4d, dropout, 'gelu', batch_first=True, norm_first=True)`:
/// `self_attn`, `linear1`, `linear2`, `norm1`, `norm2`.
#[derive(Debug)]
pub struct TransformerEncoderLayer {
    self_attn: MultiheadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    p_drop: f64,
}

impl TransformerEncoderLayer {
    /// Creates the layer's parameters under `p`.
    pub fn new(p: &Path, n_emb: i64, n_head: i64, p_drop: f64) -> Result<Self, NnError> {
        Ok(Self {
            self_attn: MultiheadAttention::new(&(p / "self_attn"), n_emb, n_head, p_drop)?,
            ff: FeedForward::new(p, n_emb)?,
            norm1: LayerNorm::new(&(p / "norm1"), n_emb)?,
            norm2: LayerNorm::new(&(p / "norm2"), n_emb)?,
            p_drop,
        })
    }

    /// # Shapes
    /// `x`: (B, T, d), `mask`: additive (T, T) → (B, T, d).
    pub fn forward_t(&self, x: &Tensor, mask: Option<&Tensor>, train: bool) -> Result<Tensor, NnError> {
        let p = self.p_drop;
        let x = residual(x, self.self_attn.forward_t(&self.norm1.forward(x)?, None, mask, train)?, p, train)?;
        residual(&x, self.ff.forward_t(&self.norm2.forward(&x)?, p, train)?, p, train)
    }
}

/// `torch.nn.TransformerDecoderLayer(d, h, 4d, dropout, 'gelu', batch_first=True, norm_first=True)`:
/// `self_attn`, `multihead_attn`, `linear1`, `linear2`, `norm1`, `norm2`, `norm3`.
#[derive(Debug)]
pub struct TransformerDecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    p_drop: f64,
}

impl TransformerDecoderLayer {
    /// Creates the layer's parameters under `p`.
    pub fn new(p: &Path, n_emb: i64, n_head: i64, p_drop: f64) -> Result<Self, NnError> {
        Ok(Self {
            self_attn: MultiheadAttention::new(&(p / "self_attn"), n_emb, n_head, p_drop)?,
            multihead_attn: MultiheadAttention::new(&(p / "multihead_attn"), n_emb, n_head, p_drop)?,
            ff: FeedForward::new(p, n_emb)?,
            norm1: LayerNorm::new(&(p / "norm1"), n_emb)?,
            norm2: LayerNorm::new(&(p / "norm2"), n_emb)?,
            norm3: LayerNorm::new(&(p / "norm3"), n_emb)?,
            p_drop,
        })
    }

    /// # Shapes
    /// `x`: (B, T, d), `memory`: (B, S, d), `tgt_mask`: additive (T, T), `memory_mask`: additive
    /// (T, S) → (B, T, d).
    pub fn forward_t(
        &self,
        x: &Tensor,
        memory: &Tensor,
        tgt_mask: Option<&Tensor>,
        memory_mask: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor, NnError> {
        let p = self.p_drop;
        let x = residual(x, self.self_attn.forward_t(&self.norm1.forward(x)?, None, tgt_mask, train)?, p, train)?;
        let x = residual(&x, self.multihead_attn.forward_t(&self.norm2.forward(&x)?, Some(memory), memory_mask, train)?, p, train)?;
        residual(&x, self.ff.forward_t(&self.norm3.forward(&x)?, p, train)?, p, train)
    }
}
