//! `ConditionalUnet1D` (Chi et al., RSS 2023) as an ONNX graph: the same network, layer for layer,
//! as `diffpolicy-nn`'s training network and the runtime's `unet1d` (whose header has the maths),
//! with the reference's parameter names as the initializers' names.
//!
//! Inputs and output keep the reference's `forward(sample, timestep, global_cond)` signature:
//! `sample` (B, T, D_a), `timestep` (B,) as f32 (a DDPM step index, or the student's EDM time),
//! `global_cond` (B, T_o·D_o) — the normalized observation window, flattened —, and for the
//! consistency student `stop_time` (B,); `output` (B, T, D_a) is the predicted noise (or sample).
//! B and T are free dimensions (T a multiple of 2^(levels − 1)).
use diffpolicy_runtime::rgb_encoder::ImageConfig;
use diffpolicy_runtime::unet1d::UnetConfig;
use diffpolicy_runtime::weights::Weights;

use crate::graph::{Attr, Dim, Graph};
use crate::Result;

/// The U-Net's weights taken from `ws` into `g`, shape-checked as the runtime takes them.
struct Builder<'a> {
    g: &'a mut Graph,
    ws: &'a mut Weights,
    cfg: &'a UnetConfig,
}

impl Builder<'_> {
    /// A weight `name` of `shape`, moved out of the checkpoint into the graph.
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<String> {
        let v = self.ws.take(name, shape)?;
        Ok(self.g.weight(name, shape, &v))
    }

    /// A per-channel vector `name` (C,) stored as (C, 1), to broadcast over (B, C, T).
    fn take_column(&mut self, name: &str, c: usize) -> Result<String> {
        let v = self.ws.take(name, &[c])?;
        Ok(self.g.weight(name, &[c, 1], &v))
    }

    fn linear(&mut self, x: &str, name: &str, cin: usize, cout: usize) -> Result<String> {
        let w = self.take(&format!("{name}.weight"), &[cout, cin])?;
        let b = self.take(&format!("{name}.bias"), &[cout])?;
        Ok(self.g.linear(x, &w, &b, name))
    }

    #[allow(clippy::too_many_arguments)]
    fn conv(&mut self, x: &str, name: &str, cin: usize, cout: usize, k: usize, stride: usize, pad: usize) -> Result<String> {
        let w = self.take(&format!("{name}.weight"), &[cout, cin, k])?;
        let b = self.take(&format!("{name}.bias"), &[cout])?;
        let attrs = vec![Attr::Ints("kernel_shape", vec![k as i64]), Attr::Ints("strides", vec![stride as i64]), Attr::Ints("pads", vec![pad as i64, pad as i64])];
        Ok(self.g.op("Conv", &[x, &w, &b], attrs, name))
    }

    fn conv_transpose(&mut self, x: &str, name: &str, c: usize) -> Result<String> {
        // PyTorch's and ONNX's ConvTranspose weights are both (in, out, k).
        let w = self.take(&format!("{name}.weight"), &[c, c, 4])?;
        let b = self.take(&format!("{name}.bias"), &[c])?;
        let attrs = vec![Attr::Ints("kernel_shape", vec![4]), Attr::Ints("strides", vec![2]), Attr::Ints("pads", vec![1, 1])];
        Ok(self.g.op("ConvTranspose", &[x, &w, &b], attrs, name))
    }

    /// Conv1dBlock: Conv1d → GroupNorm → Mish (`block.{0,1}`).
    fn conv_block(&mut self, x: &str, name: &str, cin: usize, cout: usize, groups: usize) -> Result<String> {
        let k = self.cfg.kernel_size;
        let y = self.conv(x, &format!("{name}.block.0"), cin, cout, k, 1, k / 2)?;
        let gamma = self.take_column(&format!("{name}.block.1.weight"), cout)?;
        let beta = self.take_column(&format!("{name}.block.1.bias"), cout)?;
        let y = self.g.group_norm(&y, groups, &gamma, &beta, &format!("{name}.block.1"));
        Ok(self.g.mish(&y, &format!("{name}.block.2")))
    }

    /// ConditionalResidualBlock1D on x (B, in, T) given Mish(cond) (B, D).
    fn res_block(&mut self, x: &str, mish_cond: &str, name: &str, cin: usize, cout: usize) -> Result<String> {
        let groups = self.cfg.n_groups;
        let h = self.conv_block(x, &format!("{name}.blocks.0"), cin, cout, groups)?;
        let width = if self.cfg.cond_predict_scale { 2 * cout } else { cout };
        let e = self.linear(mish_cond, &format!("{name}.cond_encoder.1"), self.cfg.cond_dim(), width)?;
        let axis2 = self.g.ints("axis2", &[2]);
        let h = if self.cfg.cond_predict_scale {
            // The reference reshapes e to (B, 2, out, 1): scale = e[:, :out], bias = e[:, out:].
            let sizes = self.g.ints("film_split", &[cout as i64, cout as i64]);
            let parts = self.g.op_n("Split", &[&e, &sizes], vec![Attr::Int("axis", 1)], &format!("{name}.film"), 2);
            let scale = self.g.op("Unsqueeze", &[&parts[0], &axis2], vec![], &format!("{name}.film_scale"));
            let bias = self.g.op("Unsqueeze", &[&parts[1], &axis2], vec![], &format!("{name}.film_bias"));
            let s = self.g.op("Mul", &[&scale, &h], vec![], &format!("{name}.film_mul"));
            self.g.op("Add", &[&s, &bias], vec![], &format!("{name}.film_add"))
        } else {
            let bias = self.g.op("Unsqueeze", &[&e, &axis2], vec![], &format!("{name}.film_bias"));
            self.g.op("Add", &[&h, &bias], vec![], &format!("{name}.film_add"))
        };
        let y = self.conv_block(&h, &format!("{name}.blocks.1"), cout, cout, groups)?;
        let r = if cin != cout { self.conv(x, &format!("{name}.residual_conv"), cin, cout, 1, 1, 0)? } else { x.to_string() };
        Ok(self.g.op("Add", &[&y, &r], vec![], &format!("{name}.out")))
    }

    /// MLP(SinEmb(t)) for t (B,): `diffusion_step_encoder.{1,3}`, shared by t and the stop time.
    fn step_embedding(&mut self, t: &str, hint: &str) -> Result<String> {
        let d = self.cfg.diffusion_step_embed_dim;
        let emb = self.g.sinusoidal_embedding(t, d, "diffusion_step_encoder.0.freqs", hint);
        // The weights are shared: take them on the first call, refer to them on the second.
        let (w1, b1, w2, b2) = ("diffusion_step_encoder.1.weight", "diffusion_step_encoder.1.bias", "diffusion_step_encoder.3.weight", "diffusion_step_encoder.3.bias");
        if self.ws.contains(w1) {
            self.take(w1, &[4 * d, d])?;
            self.take(b1, &[4 * d])?;
            self.take(w2, &[d, 4 * d])?;
            self.take(b2, &[d])?;
        }
        let hid = self.g.linear(&emb, w1, b1, &format!("{hint}/fc1"));
        let hid = self.g.mish(&hid, &format!("{hint}/mish"));
        Ok(self.g.linear(&hid, w2, b2, &format!("{hint}/fc2")))
    }
}

/// Where the U-Net's global condition comes from.
pub enum Condition<'a> {
    /// A graph input `global_cond` (B, T_o·D_o): the normalized observation window, flattened.
    Input,
    /// The cameras' encoders ([`crate::rgb_encoder`]) on `state` and `images` inputs, with the
    /// encoders' weights (`obs_encoder.*`, without the prefix), the state width and T_o.
    Images { cfg: &'a ImageConfig, weights: &'a mut Weights, state_dim: usize, n_obs_steps: usize },
}

/// Writes the U-Net into `g`, taking its weights from `ws` (reference names, no prefix).
pub fn build(g: &mut Graph, ws: &mut Weights, cfg: &UnetConfig, condition: Condition<'_>) -> Result<()> {
    cfg.validate()?;
    let (da, gdim) = (cfg.input_dim, cfg.global_cond_dim.unwrap_or(0));
    let sample = g.input("sample", &[Dim::Named("batch"), Dim::Named("horizon"), Dim::Fixed(da)]);
    let timestep = g.input("timestep", &[Dim::Named("batch")]);
    let global = match condition {
        Condition::Input => (gdim > 0).then(|| g.input("global_cond", &[Dim::Named("batch"), Dim::Fixed(gdim)])),
        Condition::Images { cfg: img, weights, state_dim, n_obs_steps } => Some(crate::rgb_encoder::condition(g, weights, img, state_dim, n_obs_steps)?),
    };
    let stop = cfg.stop_time_cond.then(|| g.input("stop_time", &[Dim::Named("batch")]));
    let mut b = Builder { g, ws, cfg };

    let mut parts = vec![b.step_embedding(&timestep, "timestep_embedding")?];
    if let Some(s) = &stop {
        parts.push(b.step_embedding(s, "stop_time_embedding")?);
    }
    parts.extend(global);
    let refs: Vec<&str> = parts.iter().map(|s| s.as_str()).collect();
    let cond = if refs.len() == 1 { refs[0].to_string() } else { b.g.op("Concat", &refs, vec![Attr::Int("axis", 1)], "cond") };
    // Every cond_encoder starts with Mish(cond): once for all blocks.
    let mish_cond = b.g.mish(&cond, "cond_encoder.0");

    let mut x = b.g.op("Transpose", &[&sample], vec![Attr::Ints("perm", vec![0, 2, 1])], "sample_bct");
    let mut dims = vec![da];
    dims.extend_from_slice(&cfg.down_dims);
    let in_out: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
    let mut skips = Vec::new();
    for (i, &(din, dout)) in in_out.iter().enumerate() {
        let p = format!("down_modules.{i}");
        x = b.res_block(&x, &mish_cond, &format!("{p}.0"), din, dout)?;
        x = b.res_block(&x, &mish_cond, &format!("{p}.1"), dout, dout)?;
        skips.push(x.clone());
        if i + 1 < in_out.len() {
            x = b.conv(&x, &format!("{p}.2.conv"), dout, dout, 3, 2, 1)?;
        }
    }
    let m = *cfg.down_dims.last().unwrap_or(&1);
    x = b.res_block(&x, &mish_cond, "mid_modules.0", m, m)?;
    x = b.res_block(&x, &mish_cond, "mid_modules.1", m, m)?;
    for (j, &(din, dout)) in in_out[1..].iter().rev().enumerate() {
        let p = format!("up_modules.{j}");
        let skip = skips.pop().unwrap_or_default();
        x = b.g.op("Concat", &[&x, &skip], vec![Attr::Int("axis", 1)], &format!("{p}.cat"));
        x = b.res_block(&x, &mish_cond, &format!("{p}.0"), 2 * dout, din)?;
        x = b.res_block(&x, &mish_cond, &format!("{p}.1"), din, din)?;
        x = b.conv_transpose(&x, &format!("{p}.2.conv"), din)?;
    }
    let d0 = cfg.down_dims[0];
    // As in the reference, final_conv keeps Conv1dBlock's default of 8 groups.
    x = b.conv_block(&x, "final_conv.0", d0, d0, 8)?;
    x = b.conv(&x, "final_conv.1", d0, da, 1, 1, 0)?;
    let y = b.g.op("Transpose", &[&x], vec![Attr::Ints("perm", vec![0, 2, 1])], "output_btc");
    b.g.output(&y, "output", &[Dim::Named("batch"), Dim::Named("horizon"), Dim::Fixed(da)]);
    Ok(())
}
