//! Diffusion Policy's `ConditionalUnet1D` (Chi et al., RSS 2023) for inference, on the runtime's
//! kernels. The maths and the parameter names are those of `diffusion_policy` (and of
//! `diffpolicy-nn`'s training network, which the parity tests compare this with):
//!
//! - cond = [MLP(SinEmb(k)) ‖ global_cond] with MLP = Linear(d, 4d) → Mish → Linear(4d, d)
//!   (`diffusion_step_encoder.{1,3}`); with `stop_time_cond` (the Consistency Policy student)
//!   cond = [MLP(SinEmb(t)) ‖ MLP(SinEmb(s)) ‖ global_cond], one shared MLP;
//!   SinEmb(k) = [sin(k·fᵢ) ‖ cos(k·fᵢ)], fᵢ = exp(−i·ln(10⁴)/(h − 1)), h = d/2, in f32;
//! - each residual block (`ConditionalResidualBlock1D`): h = Mish(GN(Conv(x))); e = Linear(Mish(cond));
//!   h ← e[:out]·h + e[out:] (FiLM with scale) or h + e; h = Mish(GN(Conv(h))); y = h + R(x) with
//!   R a 1×1 conv when the widths differ;
//! - down level i: two blocks, the skip, Conv1d(d, d, 3, 2, 1) except on the last level; two mid
//!   blocks; up level j: [x ‖ skip] → two blocks → ConvTranspose1d(d, d, 4, 2, 1) (the first down
//!   level's skip is never used, as in the reference); `final_conv`: Conv1dBlock with 8 groups,
//!   then a 1×1 conv to the input width.
//!
//! Per-step local conditioning (`local_cond_dim`) is refused by name: no checkpoint of ours uses it.
use serde::Deserialize;

use crate::error::{Result, RuntimeError};
use crate::kernels::gemm::Exec;
use crate::layers::{mish, mish_inplace, Activation, Conv1d, ConvTranspose1d, GroupNorm, Linear, PackOptions, SinusoidalPosEmb};
use crate::tensor::Seq;
use crate::weights::Weights;

fn default_dsed() -> usize {
    256
}
fn default_down_dims() -> Vec<usize> {
    vec![256, 512, 1024]
}
fn default_kernel_size() -> usize {
    3
}
fn default_n_groups() -> usize {
    8
}

/// The U-Net's constructor arguments, as the reference names them (and as the fixtures' JSON and
/// our checkpoints' `[policy.unet]` table hold them). Unknown fields are refused: a field the
/// runtime does not know might change the network.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    pub input_dim: usize,
    #[serde(default)]
    pub local_cond_dim: Option<usize>,
    #[serde(default)]
    pub global_cond_dim: Option<usize>,
    #[serde(default = "default_dsed")]
    pub diffusion_step_embed_dim: usize,
    #[serde(default = "default_down_dims")]
    pub down_dims: Vec<usize>,
    #[serde(default = "default_kernel_size")]
    pub kernel_size: usize,
    #[serde(default = "default_n_groups")]
    pub n_groups: usize,
    #[serde(default)]
    pub cond_predict_scale: bool,
    /// Condition on a stop time as well (the Consistency Policy student).
    #[serde(default)]
    pub stop_time_cond: bool,
    /// Training-time dropout: no effect on inference.
    #[serde(default)]
    pub dropout: f64,
}

impl UnetConfig {
    /// The FiLM conditioning width.
    pub fn cond_dim(&self) -> usize {
        let steps = if self.stop_time_cond { 2 } else { 1 };
        steps * self.diffusion_step_embed_dim + self.global_cond_dim.unwrap_or(0)
    }

    /// 2^(levels − 1), which the horizon must be divisible by.
    pub fn horizon_factor(&self) -> usize {
        1 << self.down_dims.len().saturating_sub(1)
    }

    /// Refuses arguments the network cannot be built with, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, message: String| Err(RuntimeError::Config { key: format!("unet.{key}"), message });
        if self.local_cond_dim.is_some() {
            return Err(RuntimeError::Unsupported("per-step local conditioning (unet.local_cond_dim) is not implemented".into()));
        }
        if self.input_dim == 0 {
            return bad("input_dim", "must be positive".into());
        }
        if self.down_dims.is_empty() || self.down_dims.len() > 30 || self.down_dims.contains(&0) {
            return bad("down_dims", format!("must list 1 to 30 positive widths, got {:?}", self.down_dims));
        }
        if self.kernel_size.is_multiple_of(2) {
            return bad("kernel_size", format!("must be odd, got {}", self.kernel_size));
        }
        if self.diffusion_step_embed_dim < 4 || !self.diffusion_step_embed_dim.is_multiple_of(2) {
            return bad("diffusion_step_embed_dim", format!("must be even and >= 4, got {}", self.diffusion_step_embed_dim));
        }
        Ok(())
    }
}

/// Conv1d → GroupNorm → Mish (`block.{0,1}`).
#[derive(Debug)]
struct ConvBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl ConvBlock {
    fn load(ws: &mut Weights, name: &str, cin: usize, cout: usize, k: usize, groups: usize, opt: PackOptions) -> Result<Self> {
        Ok(Self {
            conv: Conv1d::load(ws, &format!("{name}.block.0"), cin, cout, k, 1, k / 2, opt)?,
            norm: GroupNorm::load(ws, &format!("{name}.block.1"), groups, cout)?,
        })
    }

    fn forward(&self, x: &Seq, exec: &Exec) -> Seq {
        let mut y = self.conv.forward(x, exec);
        self.norm.forward_inplace(&mut y, Activation::Mish);
        y
    }
}

/// `ConditionalResidualBlock1D`.
#[derive(Debug)]
struct ResBlock {
    blocks: [ConvBlock; 2],
    cond_encoder: Linear,
    residual: Option<Conv1d>,
    out: usize,
    scale: bool,
}

impl ResBlock {
    #[allow(clippy::too_many_arguments)]
    fn load(ws: &mut Weights, name: &str, cin: usize, cout: usize, cond_dim: usize, cfg: &UnetConfig, opt: PackOptions) -> Result<Self> {
        let (k, g) = (cfg.kernel_size, cfg.n_groups);
        let blocks = [
            ConvBlock::load(ws, &format!("{name}.blocks.0"), cin, cout, k, g, opt)?,
            ConvBlock::load(ws, &format!("{name}.blocks.1"), cout, cout, k, g, opt)?,
        ];
        let width = if cfg.cond_predict_scale { 2 * cout } else { cout };
        let cond_encoder = Linear::load(ws, &format!("{name}.cond_encoder.1"), cond_dim, width, opt)?;
        let residual = if cin != cout { Some(Conv1d::load(ws, &format!("{name}.residual_conv"), cin, cout, 1, 1, 0, opt)?) } else { None };
        Ok(Self { blocks, cond_encoder, residual, out: cout, scale: cfg.cond_predict_scale })
    }

    /// # Shapes
    /// x (in, B, T), mish(cond) (B, D) row-major → (out, B, T).
    fn forward(&self, x: &Seq, cond_act: &[f32], exec: &Exec) -> Seq {
        let mut h = self.blocks[0].forward(x, exec);
        let e = self.cond_encoder.forward(cond_act, x.b, exec);
        let width = self.cond_encoder.out_features();
        for c in 0..self.out {
            for b in 0..x.b {
                let (scale, bias) = if self.scale { (e[b * width + c], e[b * width + self.out + c]) } else { (1.0, e[b * width + c]) };
                let i = (c * x.b + b) * x.t;
                // Same order as the reference: scale·h, then + bias.
                h.data[i..i + x.t].iter_mut().for_each(|v| *v = *v * scale + bias);
            }
        }
        let mut y = self.blocks[1].forward(&h, exec);
        match &self.residual {
            Some(r) => y.add_assign(&r.forward(x, exec)),
            None => y.add_assign(x),
        }
        y
    }
}

#[derive(Debug)]
struct DownLevel {
    res: [ResBlock; 2],
    down: Option<Conv1d>,
}

#[derive(Debug)]
struct UpLevel {
    res: [ResBlock; 2],
    up: ConvTranspose1d,
}

/// The U-Net, loaded and packed.
#[derive(Debug)]
pub struct ConditionalUnet1D {
    cfg: UnetConfig,
    step_emb: SinusoidalPosEmb,
    step_fc1: Linear,
    step_fc2: Linear,
    down: Vec<DownLevel>,
    mid: [ResBlock; 2],
    up: Vec<UpLevel>,
    final_block: ConvBlock,
    final_proj: Conv1d,
}

impl ConditionalUnet1D {
    /// Loads the network's weights (reference key names, at the root of `ws`) in `opt`'s precision.
    pub fn load(ws: &mut Weights, cfg: &UnetConfig, opt: PackOptions) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.diffusion_step_embed_dim;
        let cond_dim = cfg.cond_dim();
        let step_emb = SinusoidalPosEmb::new(d);
        let step_fc1 = Linear::load(ws, "diffusion_step_encoder.1", d, 4 * d, opt)?;
        let step_fc2 = Linear::load(ws, "diffusion_step_encoder.3", 4 * d, d, opt)?;

        let mut dims = vec![cfg.input_dim];
        dims.extend_from_slice(&cfg.down_dims);
        let in_out: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let mut down = Vec::new();
        for (i, &(din, dout)) in in_out.iter().enumerate() {
            let p = format!("down_modules.{i}");
            let last = i + 1 == in_out.len();
            down.push(DownLevel {
                res: [ResBlock::load(ws, &format!("{p}.0"), din, dout, cond_dim, cfg, opt)?, ResBlock::load(ws, &format!("{p}.1"), dout, dout, cond_dim, cfg, opt)?],
                down: if last { None } else { Some(Conv1d::load(ws, &format!("{p}.2.conv"), dout, dout, 3, 2, 1, opt)?) },
            });
        }
        let m = *cfg.down_dims.last().unwrap_or(&1);
        let mid = [ResBlock::load(ws, "mid_modules.0", m, m, cond_dim, cfg, opt)?, ResBlock::load(ws, "mid_modules.1", m, m, cond_dim, cfg, opt)?];
        let mut up = Vec::new();
        for (j, &(din, dout)) in in_out[1..].iter().rev().enumerate() {
            let p = format!("up_modules.{j}");
            up.push(UpLevel {
                res: [ResBlock::load(ws, &format!("{p}.0"), 2 * dout, din, cond_dim, cfg, opt)?, ResBlock::load(ws, &format!("{p}.1"), din, din, cond_dim, cfg, opt)?],
                up: ConvTranspose1d::load(ws, &format!("{p}.2.conv"), din, din, 4, 2, 1, opt)?,
            });
        }
        let d0 = cfg.down_dims[0];
        // As in the reference, final_conv keeps Conv1dBlock's default of 8 groups.
        let final_block = ConvBlock::load(ws, "final_conv.0", d0, d0, cfg.kernel_size, 8, opt)?;
        let final_proj = Conv1d::load(ws, "final_conv.1", d0, cfg.input_dim, 1, 1, 0, opt)?;
        Ok(Self { cfg: cfg.clone(), step_emb, step_fc1, step_fc2, down, mid, up, final_block, final_proj })
    }

    /// The configuration.
    pub fn config(&self) -> &UnetConfig {
        &self.cfg
    }

    /// MLP(SinEmb(k)) for each of the B timesteps: (B, d) row-major.
    fn encode_steps(&self, steps: &[f32], exec: &Exec) -> Vec<f32> {
        let emb = self.step_emb.forward(steps);
        let mut hid = self.step_fc1.forward(&emb, steps.len(), exec);
        mish_inplace(&mut hid);
        self.step_fc2.forward(&hid, steps.len(), exec)
    }

    /// Predicts the noise (or the clean sample).
    ///
    /// # Shapes
    /// - `sample`: (input_dim, B, T), T divisible by [`UnetConfig::horizon_factor`];
    /// - `timesteps`: (B,); `stop_times`: (B,), exactly for a `stop_time_cond` network;
    /// - `global_cond`: (B, global_cond_dim) row-major (empty without one);
    /// - returns (input_dim, B, T).
    pub fn forward(&self, sample: &Seq, timesteps: &[f32], stop_times: Option<&[f32]>, global_cond: &[f32], exec: &Exec) -> Result<Seq> {
        let cfg = &self.cfg;
        let b = sample.b;
        let input = |m: String| Err(RuntimeError::Input(m));
        if sample.c != cfg.input_dim {
            return input(format!("the sample has {} channels, the network {}", sample.c, cfg.input_dim));
        }
        if sample.t == 0 || !sample.t.is_multiple_of(cfg.horizon_factor()) {
            return input(format!("horizon {} is not a positive multiple of 2^(levels-1) = {}", sample.t, cfg.horizon_factor()));
        }
        if timesteps.len() != b {
            return input(format!("{} timesteps for a batch of {b}", timesteps.len()));
        }
        let g = cfg.global_cond_dim.unwrap_or(0);
        if global_cond.len() != b * g {
            return input(format!("global_cond has {} values, expected B x {g} = {}", global_cond.len(), b * g));
        }
        let d = cfg.diffusion_step_embed_dim;
        let mut parts = vec![self.encode_steps(timesteps, exec)];
        match (cfg.stop_time_cond, stop_times) {
            (true, Some(s)) if s.len() == b => parts.push(self.encode_steps(s, exec)),
            (true, _) => return input(format!("a stop-time network needs {b} stop times")),
            (false, Some(_)) => return input("this network has no stop-time conditioning".into()),
            (false, None) => {}
        }
        let cd = cfg.cond_dim();
        let mut cond = vec![0.0f32; b * cd];
        for bi in 0..b {
            for (pi, p) in parts.iter().enumerate() {
                cond[bi * cd + pi * d..bi * cd + (pi + 1) * d].copy_from_slice(&p[bi * d..(bi + 1) * d]);
            }
            cond[bi * cd + parts.len() * d..(bi + 1) * cd].copy_from_slice(&global_cond[bi * g..(bi + 1) * g]);
        }
        // Every cond_encoder starts with Mish(cond): once for all blocks.
        cond.iter_mut().for_each(|v| *v = mish(*v));

        let mut x = sample.clone();
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            x = level.res[0].forward(&x, &cond, exec);
            x = level.res[1].forward(&x, &cond, exec);
            match &level.down {
                Some(dn) => {
                    let next = dn.forward(&x, exec);
                    skips.push(x);
                    x = next;
                }
                None => skips.push(x.clone()),
            }
        }
        for m in &self.mid {
            x = m.forward(&x, &cond, exec);
        }
        for level in &self.up {
            let skip = skips.pop().ok_or_else(|| RuntimeError::Input("internal: U-Net skip stack underflow".into()))?;
            x = x.cat_channels(&skip);
            x = level.res[0].forward(&x, &cond, exec);
            x = level.res[1].forward(&x, &cond, exec);
            x = level.up.forward(&x, exec);
        }
        Ok(self.final_proj.forward(&self.final_block.forward(&x, exec), exec))
    }
}
