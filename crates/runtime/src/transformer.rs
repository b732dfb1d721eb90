//! Diffusion Policy's `TransformerForDiffusion` ("DP-T"; Chi et al., RSS 2023, after minGPT and
//! Vaswani et al. 2017) for inference, on the runtime's kernels. The maths and the parameter names
//! are `diffusion_policy`'s (and `diffpolicy-nn`'s training network's, which the parity tests
//! compare this with). With d = n_emb, T action tokens and T_o observation tokens:
//!
//! - encoder–decoder (`time_as_cond`, the default): condition tokens
//!   c = [SinEmb_d(k) ‖ cond_obs_emb(obs₁ … obs_{T_o})] + cond_pos_emb[:1 + T_o] (the sinusoidal
//!   step embedding used directly, no MLP); memory = Linear(4d, d)(Mish(Linear(d, 4d)(c)))
//!   (`encoder.{0,2}`), or n_cond_layers pre-norm encoder layers (`encoder.layers.l`);
//!   x = input_emb(sample) + pos_emb[:T], then n_layer pre-norm decoder layers
//!   (`decoder.layers.l`): x += SA(norm1(x), mask); x += CA(norm2(x), memory, memory_mask);
//!   x += FF(norm3(x));
//! - encoder-only (`time_as_cond = false`): the time token first, T + 1 tokens through n_layer
//!   pre-norm encoder layers (x += SA(norm1(x), mask); x += FF(norm2(x))), its output dropped;
//! - output = head(ln_f(x)).
//!
//! Attention: heads of width d_h = d/h, softmax(Q Kᵀ/√d_h + M) V, the packed
//! `in_proj_weight` = [W_q; W_k; W_v] and `in_proj_bias`, then `out_proj`; FF =
//! linear2(GELU(linear1(x))) with the exact (erf) GELU. The additive masks `mask` and
//! `memory_mask` (0 or −∞) are read from the checkpoint, as the reference loads its buffers
//! (causal: token t sees t' ≤ t; memory: action token t sees condition token s iff t ≥ s − 1).
//! Dropout is off at inference.
//!
//! Tokens are stored as [`Seq`] (d, B, T): the features are the channels, so each Linear is one
//! packed matrix product over all B·T tokens.
use serde::Deserialize;

use crate::error::{Result, RuntimeError};
use crate::kernels::gemm::Exec;
use crate::layers::{gelu, mish, Activation, LayerNorm, Linear, PackOptions, SinusoidalPosEmb};
use crate::tensor::Seq;
use crate::weights::Weights;

fn default_n_layer() -> usize {
    8
}
fn default_n_head() -> usize {
    4
}
fn default_n_emb() -> usize {
    256
}
fn default_p_drop_attn() -> f64 {
    0.3
}
fn default_true() -> bool {
    true
}

/// The transformer's constructor arguments, as the reference names them (the fixtures' JSON and
/// our checkpoints' `[policy.transformer]` table). Unknown fields are refused. The data-dependent
/// widths (`input_dim`, `output_dim`, `horizon`, `n_obs_steps`, `cond_dim`) are filled in from
/// the checkpoint by [`crate::checkpoint`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    #[serde(default)]
    pub input_dim: usize,
    #[serde(default)]
    pub output_dim: usize,
    #[serde(default)]
    pub horizon: usize,
    #[serde(default)]
    pub n_obs_steps: Option<usize>,
    #[serde(default)]
    pub cond_dim: usize,
    #[serde(default = "default_n_layer")]
    pub n_layer: usize,
    #[serde(default = "default_n_head")]
    pub n_head: usize,
    #[serde(default = "default_n_emb")]
    pub n_emb: usize,
    /// Training-time dropout: no effect on inference.
    #[serde(default)]
    pub p_drop_emb: f64,
    /// Training-time dropout: no effect on inference.
    #[serde(default = "default_p_drop_attn")]
    pub p_drop_attn: f64,
    #[serde(default = "default_true")]
    pub causal_attn: bool,
    #[serde(default = "default_true")]
    pub time_as_cond: bool,
    #[serde(default = "default_true")]
    pub obs_as_cond: bool,
    #[serde(default)]
    pub n_cond_layers: usize,
}

impl TransformerConfig {
    /// T_o: `n_obs_steps`, or the horizon when unset (as the reference).
    pub fn obs_steps(&self) -> usize {
        self.n_obs_steps.unwrap_or(self.horizon)
    }

    /// Tokens of the trunk: T, or T + 1 encoder-only.
    pub fn trunk_tokens(&self) -> usize {
        self.horizon + usize::from(!self.time_as_cond)
    }

    /// Condition tokens: 1 + T_o with observations, 1 without, 0 encoder-only.
    pub fn cond_tokens(&self) -> usize {
        usize::from(self.time_as_cond) + if self.cond_dim > 0 { self.obs_steps() } else { 0 }
    }

    /// Refuses arguments the network cannot be built with, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, message: String| Err(RuntimeError::Config { key: format!("transformer.{key}"), message });
        for (key, v) in [("input_dim", self.input_dim), ("output_dim", self.output_dim), ("horizon", self.horizon), ("n_layer", self.n_layer), ("n_head", self.n_head)] {
            if v == 0 {
                return bad(key, "must be positive".into());
            }
        }
        if self.obs_steps() == 0 {
            return bad("n_obs_steps", "must be positive".into());
        }
        if self.n_emb < 4 || !self.n_emb.is_multiple_of(2) || !self.n_emb.is_multiple_of(self.n_head) {
            return bad("n_emb", format!("must be even, >= 4 and divisible by n_head = {}, got {}", self.n_head, self.n_emb));
        }
        if self.cond_dim > 0 && !self.obs_as_cond {
            return bad("obs_as_cond", format!("false, but cond_dim is {}", self.cond_dim));
        }
        if !self.time_as_cond && (self.cond_dim > 0 || self.n_cond_layers > 0) {
            return bad("time_as_cond", "the encoder-only network (false) has no condition tokens or condition encoder".into());
        }
        Ok(())
    }
}

/// `nn.MultiheadAttention` (batch first) with its packed input projection.
#[derive(Debug)]
struct Attention {
    /// Self-attention: [W_q; W_k; W_v] at once; cross-attention: W_q alone.
    q_or_qkv: Linear,
    /// Cross-attention's [W_k; W_v] (on the memory).
    kv: Option<Linear>,
    out_proj: Linear,
    d: usize,
    heads: usize,
}

impl Attention {
    fn load(ws: &mut Weights, name: &str, d: usize, heads: usize, cross: bool, opt: PackOptions) -> Result<Self> {
        let w = ws.take(&format!("{name}.in_proj_weight"), &[3 * d, d])?;
        let b = ws.take(&format!("{name}.in_proj_bias"), &[3 * d])?;
        let (q_or_qkv, kv) = if cross {
            (Linear::from_parts(&w[..d * d], &b[..d], d, d, opt), Some(Linear::from_parts(&w[d * d..], &b[d..], d, 2 * d, opt)))
        } else {
            (Linear::from_parts(&w, &b, d, 3 * d, opt), None)
        };
        Ok(Self { q_or_qkv, kv, out_proj: Linear::load(ws, &format!("{name}.out_proj"), d, d, opt)?, d, heads })
    }

    /// # Shapes
    /// x (d, B, T); memory (d, B, S) for cross-attention; mask (T, S) additive, row stride
    /// `mask_cols` (the stored mask's width, of which the first S columns are used) → (d, B, T).
    fn forward(&self, x: &Seq, memory: Option<&Seq>, mask: Option<(&[f32], usize)>, exec: &Exec) -> Seq {
        let d = self.d;
        // Self-attention reads Q, K and V from one projection (channels 0, d, 2d of it).
        let projected = self.q_or_qkv.forward_seq(x, exec);
        let cross = match (memory, &self.kv) {
            (Some(m), Some(kv)) => Some(kv.forward_seq(m, exec)),
            _ => None,
        };
        let (q, q0) = (&projected, 0);
        let (kv, k0, v0) = match &cross {
            Some(kv) => (kv, 0, d),
            None => (&projected, d, 2 * d),
        };
        let (b, t, s) = (x.b, x.t, kv.t);
        let dh = d / self.heads;
        let scale = 1.0 / (dh as f32).sqrt();
        let mut y = Seq::zeros(d, b, t);
        // One head of one batch item at a time, gathered token-major.
        let (mut qh, mut kh, mut vh) = (vec![0.0f32; t * dh], vec![0.0f32; s * dh], vec![0.0f32; s * dh]);
        let mut p = vec![0.0f32; s];
        for bi in 0..b {
            for h in 0..self.heads {
                for e in 0..dh {
                    let c = h * dh + e;
                    for (ti, v) in q.row(q0 + c, bi).iter().enumerate() {
                        qh[ti * dh + e] = *v;
                    }
                    for (si, (k, v)) in kv.row(k0 + c, bi).iter().zip(kv.row(v0 + c, bi)).enumerate() {
                        kh[si * dh + e] = *k;
                        vh[si * dh + e] = *v;
                    }
                }
                for ti in 0..t {
                    let qt = &qh[ti * dh..(ti + 1) * dh];
                    let mut max = f32::NEG_INFINITY;
                    for (si, ps) in p.iter_mut().enumerate() {
                        let dot: f32 = qt.iter().zip(&kh[si * dh..(si + 1) * dh]).map(|(a, b)| a * b).sum();
                        *ps = dot * scale + mask.map_or(0.0, |(m, cols)| m[ti * cols + si]);
                        max = max.max(*ps);
                    }
                    // A fully masked row (the stored masks have none) gives zeros, not NaN.
                    let mut sum = 0.0f32;
                    for ps in p.iter_mut() {
                        *ps = if max == f32::NEG_INFINITY { 0.0 } else { (*ps - max).exp() };
                        sum += *ps;
                    }
                    let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
                    for e in 0..dh {
                        let acc: f32 = p.iter().enumerate().map(|(si, ps)| ps * vh[si * dh + e]).sum();
                        y.data[((h * dh + e) * b + bi) * t + ti] = acc * inv;
                    }
                }
            }
        }
        self.out_proj.forward_seq(&y, exec)
    }
}

/// linear2(GELU(linear1(x))).
#[derive(Debug)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
}

impl FeedForward {
    fn load(ws: &mut Weights, name: &str, d: usize, opt: PackOptions) -> Result<Self> {
        Ok(Self { linear1: Linear::load(ws, &format!("{name}.linear1"), d, 4 * d, opt)?, linear2: Linear::load(ws, &format!("{name}.linear2"), 4 * d, d, opt)? })
    }

    fn forward(&self, x: &Seq, exec: &Exec) -> Seq {
        let mut h = self.linear1.forward_seq(x, exec);
        h.data.iter_mut().for_each(|v| *v = gelu(*v));
        self.linear2.forward_seq(&h, exec)
    }
}

/// A pre-norm `TransformerEncoderLayer`.
#[derive(Debug)]
struct EncoderLayer {
    self_attn: Attention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
}

impl EncoderLayer {
    fn load(ws: &mut Weights, name: &str, d: usize, heads: usize, opt: PackOptions) -> Result<Self> {
        Ok(Self {
            self_attn: Attention::load(ws, &format!("{name}.self_attn"), d, heads, false, opt)?,
            ff: FeedForward::load(ws, name, d, opt)?,
            norm1: LayerNorm::load(ws, &format!("{name}.norm1"), d)?,
            norm2: LayerNorm::load(ws, &format!("{name}.norm2"), d)?,
        })
    }

    fn forward(&self, x: &mut Seq, mask: Option<(&[f32], usize)>, exec: &Exec) {
        x.add_assign(&self.self_attn.forward(&self.norm1.forward(x, Activation::None), None, mask, exec));
        x.add_assign(&self.ff.forward(&self.norm2.forward(x, Activation::None), exec));
    }
}

/// A pre-norm `TransformerDecoderLayer`.
#[derive(Debug)]
struct DecoderLayer {
    self_attn: Attention,
    cross_attn: Attention,
    ff: FeedForward,
    norms: [LayerNorm; 3],
}

impl DecoderLayer {
    fn load(ws: &mut Weights, name: &str, d: usize, heads: usize, opt: PackOptions) -> Result<Self> {
        Ok(Self {
            self_attn: Attention::load(ws, &format!("{name}.self_attn"), d, heads, false, opt)?,
            cross_attn: Attention::load(ws, &format!("{name}.multihead_attn"), d, heads, true, opt)?,
            ff: FeedForward::load(ws, name, d, opt)?,
            norms: [
                LayerNorm::load(ws, &format!("{name}.norm1"), d)?,
                LayerNorm::load(ws, &format!("{name}.norm2"), d)?,
                LayerNorm::load(ws, &format!("{name}.norm3"), d)?,
            ],
        })
    }

    fn forward(&self, x: &mut Seq, memory: &Seq, mask: Option<(&[f32], usize)>, memory_mask: Option<(&[f32], usize)>, exec: &Exec) {
        let n = |i: usize, x: &Seq| self.norms[i].forward(x, Activation::None);
        x.add_assign(&self.self_attn.forward(&n(0, x), None, mask, exec));
        x.add_assign(&self.cross_attn.forward(&n(1, x), Some(memory), memory_mask, exec));
        x.add_assign(&self.ff.forward(&n(2, x), exec));
    }
}

#[derive(Debug)]
enum CondEncoder {
    Mlp(Linear, Linear),
    Layers(Vec<EncoderLayer>),
}

#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // one per network
enum Trunk {
    EncoderDecoder {
        cond_obs_emb: Option<Linear>,
        /// (T_c, d) row-major.
        cond_pos_emb: Vec<f32>,
        encoder: CondEncoder,
        decoder: Vec<DecoderLayer>,
        /// (T, T_c), with `causal_attn` and observations.
        memory_mask: Option<Vec<f32>>,
    },
    EncoderOnly(Vec<EncoderLayer>),
}

/// The transformer, loaded and packed.
#[derive(Debug)]
pub struct TransformerForDiffusion {
    cfg: TransformerConfig,
    time_emb: SinusoidalPosEmb,
    input_emb: Linear,
    /// (trunk tokens, d) row-major.
    pos_emb: Vec<f32>,
    trunk: Trunk,
    /// (trunk tokens, trunk tokens), with `causal_attn`.
    mask: Option<Vec<f32>>,
    ln_f: LayerNorm,
    head: Linear,
}

/// `n` encoder layers under `{name}.layers.l`.
fn encoder_layers(ws: &mut Weights, name: &str, n: usize, d: usize, heads: usize, opt: PackOptions) -> Result<Vec<EncoderLayer>> {
    (0..n).map(|l| EncoderLayer::load(ws, &format!("{name}.layers.{l}"), d, heads, opt)).collect()
}

/// Adds the first tokens of a (N, d) row-major positional embedding to x (d, B, T).
fn add_positions(x: &mut Seq, pos: &[f32]) {
    let (b, t) = (x.b, x.t);
    let d = x.c;
    for c in 0..d {
        for bi in 0..b {
            let i = (c * b + bi) * t;
            x.data[i..i + t].iter_mut().enumerate().for_each(|(ti, v)| *v += pos[ti * d + c]);
        }
    }
}

impl TransformerForDiffusion {
    /// Loads the network's weights (reference key names, at the root of `ws`) in `opt`'s precision.
    pub fn load(ws: &mut Weights, cfg: &TransformerConfig, opt: PackOptions) -> Result<Self> {
        cfg.validate()?;
        let (d, heads) = (cfg.n_emb, cfg.n_head);
        let (t, tc) = (cfg.trunk_tokens(), cfg.cond_tokens());
        // ModuleAttrMixin's empty parameter.
        ws.take("_dummy_variable", &[0])?;
        let input_emb = Linear::load(ws, "input_emb", cfg.input_dim, d, opt)?;
        let pos_emb = ws.take("pos_emb", &[1, t, d])?;
        let trunk = if cfg.time_as_cond {
            let cond_obs_emb = if cfg.cond_dim > 0 { Some(Linear::load(ws, "cond_obs_emb", cfg.cond_dim, d, opt)?) } else { None };
            let cond_pos_emb = ws.take("cond_pos_emb", &[1, tc, d])?;
            let encoder = if cfg.n_cond_layers > 0 {
                CondEncoder::Layers(encoder_layers(ws, "encoder", cfg.n_cond_layers, d, heads, opt)?)
            } else {
                CondEncoder::Mlp(Linear::load(ws, "encoder.0", d, 4 * d, opt)?, Linear::load(ws, "encoder.2", 4 * d, d, opt)?)
            };
            let decoder = (0..cfg.n_layer).map(|l| DecoderLayer::load(ws, &format!("decoder.layers.{l}"), d, heads, opt)).collect::<Result<_>>()?;
            let memory_mask = if cfg.causal_attn && cfg.cond_dim > 0 { Some(ws.take("memory_mask", &[t, tc])?) } else { None };
            Trunk::EncoderDecoder { cond_obs_emb, cond_pos_emb, encoder, decoder, memory_mask }
        } else {
            Trunk::EncoderOnly(encoder_layers(ws, "encoder", cfg.n_layer, d, heads, opt)?)
        };
        let mask = if cfg.causal_attn { Some(ws.take("mask", &[t, t])?) } else { None };
        Ok(Self {
            cfg: cfg.clone(),
            time_emb: SinusoidalPosEmb::new(d),
            input_emb,
            pos_emb,
            trunk,
            mask,
            ln_f: LayerNorm::load(ws, "ln_f", d)?,
            head: Linear::load(ws, "head", d, cfg.output_dim, opt)?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TransformerConfig {
        &self.cfg
    }

    /// Predicts the noise (or the clean sample).
    ///
    /// # Shapes
    /// - `sample`: (input_dim, B, T), 1 ≤ T ≤ horizon;
    /// - `timesteps`: (B,);
    /// - `cond`: (B, T_o, cond_dim) row-major, 1 ≤ T_o ≤ n_obs_steps (empty without cond_dim);
    /// - returns (output_dim, B, T).
    pub fn forward(&self, sample: &Seq, timesteps: &[f32], cond: &[f32], exec: &Exec) -> Result<Seq> {
        let cfg = &self.cfg;
        let (b, t) = (sample.b, sample.t);
        let input = |m: String| Err(RuntimeError::Input(m));
        if sample.c != cfg.input_dim || t == 0 || t > cfg.horizon {
            return input(format!("the sample is ({}, B, {t}), the network takes ({}, B, 1..={})", sample.c, cfg.input_dim, cfg.horizon));
        }
        if timesteps.len() != b {
            return input(format!("{} timesteps for a batch of {b}", timesteps.len()));
        }
        let d = cfg.n_emb;
        // The time token (B, d) → (d, B, 1).
        let time = Seq::from_btc(&self.time_emb.forward(timesteps), b, 1, d);
        let mut x = self.input_emb.forward_seq(sample, exec);
        let x = match &self.trunk {
            Trunk::EncoderOnly(layers) => {
                if !cond.is_empty() {
                    return input("the encoder-only transformer takes no observation condition".into());
                }
                let n = cfg.trunk_tokens();
                let mut h = concat_tokens(&time, &x);
                add_positions(&mut h, &self.pos_emb);
                for l in layers {
                    l.forward(&mut h, mask_of(&self.mask, n), exec);
                }
                drop_first_token(&h)
            }
            Trunk::EncoderDecoder { cond_obs_emb, cond_pos_emb, encoder, decoder, memory_mask } => {
                let mut c = match cond_obs_emb {
                    Some(emb) => {
                        let dc = cfg.cond_dim;
                        let to = if b == 0 || !cond.len().is_multiple_of(b * dc) { 0 } else { cond.len() / (b * dc) };
                        if to == 0 || to > cfg.obs_steps() {
                            return input(format!("cond has {} values, expected (B={b}, 1..={}, {dc})", cond.len(), cfg.obs_steps()));
                        }
                        concat_tokens(&time, &emb.forward_seq(&Seq::from_btc(cond, b, to, dc), exec))
                    }
                    None if cond.is_empty() => time,
                    None => return input("this transformer has no observation condition (cond_dim 0), but one was given".into()),
                };
                add_positions(&mut c, cond_pos_emb);
                let memory = match encoder {
                    CondEncoder::Mlp(fc1, fc2) => {
                        let mut h = fc1.forward_seq(&c, exec);
                        h.data.iter_mut().for_each(|v| *v = mish(*v));
                        fc2.forward_seq(&h, exec)
                    }
                    CondEncoder::Layers(layers) => {
                        for l in layers {
                            l.forward(&mut c, None, exec);
                        }
                        c
                    }
                };
                add_positions(&mut x, &self.pos_emb);
                for l in decoder {
                    l.forward(&mut x, &memory, mask_of(&self.mask, cfg.trunk_tokens()), mask_of(memory_mask, cfg.cond_tokens()), exec);
                }
                x
            }
        };
        Ok(self.head.forward_seq(&self.ln_f.forward(&x, Activation::None), exec))
    }
}

/// A stored mask with its row stride.
fn mask_of(m: &Option<Vec<f32>>, cols: usize) -> Option<(&[f32], usize)> {
    m.as_deref().map(|m| (m, cols))
}

/// [a ‖ b] along the tokens (same channels and batch).
fn concat_tokens(a: &Seq, b: &Seq) -> Seq {
    let t = a.t + b.t;
    let mut out = Seq::zeros(a.c, a.b, t);
    for c in 0..a.c {
        for bi in 0..a.b {
            let dst = &mut out.data[(c * a.b + bi) * t..(c * a.b + bi + 1) * t];
            dst[..a.t].copy_from_slice(a.row(c, bi));
            dst[a.t..].copy_from_slice(b.row(c, bi));
        }
    }
    out
}

/// The tokens after the first.
fn drop_first_token(x: &Seq) -> Seq {
    let t = x.t - 1;
    let mut out = Seq::zeros(x.c, x.b, t);
    for c in 0..x.c {
        for bi in 0..x.b {
            out.data[(c * x.b + bi) * t..(c * x.b + bi + 1) * t].copy_from_slice(&x.row(c, bi)[1..]);
        }
    }
    out
}
