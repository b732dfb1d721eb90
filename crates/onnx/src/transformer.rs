//! Diffusion Policy's `TransformerForDiffusion` ("DP-T"; Chi et al., RSS 2023) as an ONNX graph:
//! the encoder–decoder network our checkpoints hold, layer for layer as `diffpolicy-nn`'s training
//! network and the runtime's `transformer` (whose header has the maths), with the reference's
//! parameter names as the initializers' names.
//!
//! Inputs and output keep the reference's `forward(sample, timestep, cond)` signature: `sample`
//! (B, T, D_a), `timestep` (B,) as f32, `cond` (B, T_o, D_o) — the normalized observation window,
//! not flattened (each step is a condition token) —; `output` (B, T, D_a). B is free; T and T_o
//! are fixed to the checkpoint's horizon and T_o, because the positional embeddings and the
//! attention masks are stored for exactly those.
//!
//! Attention is written out (`MatMul → Mul 1/√d_h → Add mask → Softmax → MatMul`) over heads
//! reshaped to (B, h, T, d_h); the packed `in_proj_weight` stays one initializer, split in the
//! graph for cross-attention (queries from the actions, keys and values from the memory). The
//! masks (0 or −∞) are the checkpoint's own `mask` and `memory_mask`.
use diffpolicy_runtime::transformer::TransformerConfig;
use diffpolicy_runtime::weights::Weights;

use crate::graph::{Attr, Dim, Graph};
use crate::{ExportError, Result};

struct Builder<'a> {
    g: &'a mut Graph,
    ws: &'a mut Weights,
    d: usize,
    heads: usize,
}

impl Builder<'_> {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<String> {
        let v = self.ws.take(name, shape)?;
        Ok(self.g.weight(name, shape, &v))
    }

    /// Linear(cin → cout) over the last axis of tokens (B, T, cin).
    fn linear(&mut self, x: &str, name: &str, cin: usize, cout: usize) -> Result<String> {
        let w = self.take(&format!("{name}.weight"), &[cout, cin])?;
        let b = self.take(&format!("{name}.bias"), &[cout])?;
        Ok(self.g.linear_tokens(x, &w, &b, name))
    }

    fn layer_norm(&mut self, x: &str, name: &str) -> Result<String> {
        let d = self.d;
        let gamma = self.take(&format!("{name}.weight"), &[d])?;
        let beta = self.take(&format!("{name}.bias"), &[d])?;
        Ok(self.g.layer_norm(x, &gamma, &beta, name))
    }

    /// (B, T, d) → (B, h, T, d_h).
    fn split_heads(&mut self, x: &str, hint: &str) -> String {
        let shape = self.g.ints(&format!("{hint}/heads_shape"), &[0, 0, self.heads as i64, (self.d / self.heads) as i64]);
        let r = self.g.op("Reshape", &[x, &shape], vec![], &format!("{hint}/heads"));
        self.g.op("Transpose", &[&r], vec![Attr::Ints("perm", vec![0, 2, 1, 3])], &format!("{hint}/bhtd"))
    }

    /// `nn.MultiheadAttention` (batch first): x (B, T, d) attends to `memory` (B, S, d), or to
    /// itself, under an additive `mask` (T, S) initializer.
    fn attention(&mut self, x: &str, memory: Option<&str>, mask: Option<&str>, name: &str) -> Result<String> {
        let d = self.d;
        let w = self.take(&format!("{name}.in_proj_weight"), &[3 * d, d])?;
        let b = self.take(&format!("{name}.in_proj_bias"), &[3 * d])?;
        let (q, k, v) = match memory {
            None => {
                let qkv = self.g.linear_tokens(x, &w, &b, &format!("{name}/qkv"));
                let sizes = self.g.ints(&format!("{name}/qkv_sizes"), &[d as i64; 3]);
                let p = self.g.op_n("Split", &[&qkv, &sizes], vec![Attr::Int("axis", 2)], &format!("{name}/qkv_split"), 3);
                (p[0].clone(), p[1].clone(), p[2].clone())
            }
            Some(m) => {
                // [W_q; W_k; W_v]: W_q on the actions, [W_k; W_v] on the memory.
                let sizes = self.g.ints(&format!("{name}/q_kv_sizes"), &[d as i64, 2 * d as i64]);
                let ws = self.g.op_n("Split", &[&w, &sizes], vec![Attr::Int("axis", 0)], &format!("{name}/w_split"), 2);
                let bs = self.g.op_n("Split", &[&b, &sizes], vec![Attr::Int("axis", 0)], &format!("{name}/b_split"), 2);
                let q = self.g.linear_tokens(x, &ws[0], &bs[0], &format!("{name}/q"));
                let kv = self.g.linear_tokens(m, &ws[1], &bs[1], &format!("{name}/kv"));
                let sizes = self.g.ints(&format!("{name}/kv_sizes"), &[d as i64; 2]);
                let p = self.g.op_n("Split", &[&kv, &sizes], vec![Attr::Int("axis", 2)], &format!("{name}/kv_split"), 2);
                (q, p[0].clone(), p[1].clone())
            }
        };
        let (q, k, v) = (self.split_heads(&q, &format!("{name}/q")), self.split_heads(&k, &format!("{name}/k")), self.split_heads(&v, &format!("{name}/v")));
        let kt = self.g.op("Transpose", &[&k], vec![Attr::Ints("perm", vec![0, 1, 3, 2])], &format!("{name}/kt"));
        let scores = self.g.op("MatMul", &[&q, &kt], vec![], &format!("{name}/scores"));
        let scale = self.g.weight(&format!("{name}/scale"), &[], &[1.0 / ((d / self.heads) as f32).sqrt()]);
        let mut scores = self.g.op("Mul", &[&scores, &scale], vec![], &format!("{name}/scaled"));
        if let Some(m) = mask {
            scores = self.g.op("Add", &[&scores, m], vec![], &format!("{name}/masked"));
        }
        let p = self.g.op("Softmax", &[&scores], vec![Attr::Int("axis", -1)], &format!("{name}/softmax"));
        let y = self.g.op("MatMul", &[&p, &v], vec![], &format!("{name}/attend"));
        let y = self.g.op("Transpose", &[&y], vec![Attr::Ints("perm", vec![0, 2, 1, 3])], &format!("{name}/bthd"));
        let shape = self.g.ints(&format!("{name}/merge_shape"), &[0, 0, d as i64]);
        let y = self.g.op("Reshape", &[&y, &shape], vec![], &format!("{name}/merge"));
        self.linear(&y, &format!("{name}.out_proj"), d, d)
    }

    /// linear2(GELU(linear1(x))).
    fn feed_forward(&mut self, x: &str, name: &str) -> Result<String> {
        let d = self.d;
        let h = self.linear(x, &format!("{name}.linear1"), d, 4 * d)?;
        let h = self.g.gelu(&h, &format!("{name}.activation"));
        self.linear(&h, &format!("{name}.linear2"), 4 * d, d)
    }

    fn add(&mut self, a: &str, b: &str, hint: &str) -> String {
        self.g.op("Add", &[a, b], vec![], hint)
    }

    /// A pre-norm `TransformerEncoderLayer` (no mask: the condition encoder's).
    fn encoder_layer(&mut self, x: &str, name: &str) -> Result<String> {
        let n = self.layer_norm(x, &format!("{name}.norm1"))?;
        let a = self.attention(&n, None, None, &format!("{name}.self_attn"))?;
        let x = self.add(x, &a, &format!("{name}/residual1"));
        let n = self.layer_norm(&x, &format!("{name}.norm2"))?;
        let f = self.feed_forward(&n, name)?;
        Ok(self.add(&x, &f, &format!("{name}/residual2")))
    }

    /// A pre-norm `TransformerDecoderLayer`.
    fn decoder_layer(&mut self, x: &str, memory: &str, mask: Option<&str>, memory_mask: Option<&str>, name: &str) -> Result<String> {
        let n = self.layer_norm(x, &format!("{name}.norm1"))?;
        let a = self.attention(&n, None, mask, &format!("{name}.self_attn"))?;
        let x = self.add(x, &a, &format!("{name}/residual1"));
        let n = self.layer_norm(&x, &format!("{name}.norm2"))?;
        let a = self.attention(&n, Some(memory), memory_mask, &format!("{name}.multihead_attn"))?;
        let x = self.add(&x, &a, &format!("{name}/residual2"));
        let n = self.layer_norm(&x, &format!("{name}.norm3"))?;
        let f = self.feed_forward(&n, name)?;
        Ok(self.add(&x, &f, &format!("{name}/residual3")))
    }
}

/// Writes the transformer into `g`, taking its weights from `ws` (reference names, no prefix).
/// `cfg` has its data-dependent widths filled in (as [`diffpolicy_runtime::checkpoint`] does).
pub fn build(g: &mut Graph, ws: &mut Weights, cfg: &TransformerConfig) -> Result<()> {
    cfg.validate()?;
    if !cfg.time_as_cond || cfg.cond_dim == 0 {
        // Our checkpoints always condition on the observations through the decoder's memory.
        return Err(ExportError::Unsupported("transformer.time_as_cond = false or no observation condition (it writes the encoder-decoder network)".into()));
    }
    let (d, t, to, tc) = (cfg.n_emb, cfg.horizon, cfg.obs_steps(), cfg.cond_tokens());
    let sample = g.input("sample", &[Dim::Named("batch"), Dim::Fixed(t), Dim::Fixed(cfg.input_dim)]);
    let timestep = g.input("timestep", &[Dim::Named("batch")]);
    let cond = g.input("cond", &[Dim::Named("batch"), Dim::Fixed(to), Dim::Fixed(cfg.cond_dim)]);
    let mut b = Builder { g, ws, d, heads: cfg.n_head };
    // ModuleAttrMixin's empty parameter holds nothing.
    b.ws.take("_dummy_variable", &[0])?;

    // Condition tokens: [SinEmb(t) ‖ cond_obs_emb(obs)] + cond_pos_emb, then the encoder.
    let time = b.g.sinusoidal_embedding(&timestep, d, "time_emb.freqs", "time_emb");
    let axis1 = b.g.ints("axis1", &[1]);
    let time = b.g.op("Unsqueeze", &[&time, &axis1], vec![], "time_token");
    let obs = b.linear(&cond, "cond_obs_emb", cfg.cond_dim, d)?;
    let c = b.g.op("Concat", &[&time, &obs], vec![Attr::Int("axis", 1)], "cond_tokens");
    let cpe = b.take("cond_pos_emb", &[1, tc, d])?;
    let mut memory = b.add(&c, &cpe, "cond_tokens/positions");
    if cfg.n_cond_layers > 0 {
        for l in 0..cfg.n_cond_layers {
            memory = b.encoder_layer(&memory, &format!("encoder.layers.{l}"))?;
        }
    } else {
        let h = b.linear(&memory, "encoder.0", d, 4 * d)?;
        let h = b.g.mish(&h, "encoder.1");
        memory = b.linear(&h, "encoder.2", 4 * d, d)?;
    }

    // Action tokens through the decoder.
    let x = b.linear(&sample, "input_emb", cfg.input_dim, d)?;
    let pe = b.take("pos_emb", &[1, t, d])?;
    let mut x = b.add(&x, &pe, "tokens/positions");
    let masks = if cfg.causal_attn { Some((b.take("mask", &[t, t])?, b.take("memory_mask", &[t, tc])?)) } else { None };
    for l in 0..cfg.n_layer {
        let (m, mm) = masks.as_ref().map(|(m, mm)| (m.as_str(), mm.as_str())).unzip();
        x = b.decoder_layer(&x, &memory, m, mm, &format!("decoder.layers.{l}"))?;
    }
    let x = b.layer_norm(&x, "ln_f")?;
    let y = b.linear(&x, "head", d, cfg.output_dim)?;
    b.g.output(&y, "output", &[Dim::Named("batch"), Dim::Fixed(t), Dim::Fixed(cfg.output_dim)]);
    Ok(())
}
