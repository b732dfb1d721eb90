//! DP3's point-cloud observation encoder (Ze et al., "3D Diffusion Policy", RSS 2024, §3.1) for
//! inference: a compact PointNet (Qi et al., CVPR 2017) without T-Nets over each observation
//! step's points, and a small MLP over the robot state, as `DP3Encoder` in DP3's
//! `pointnet_extractor.py` (and `diffpolicy-nn`'s training encoder, which the parity tests compare
//! this with).
//!
//! A point-cloud policy's observation vector per step is `[state (D_s) ‖ points (N·C)]`, the N
//! points (x, y, z[, r, g, b]) flattened point-major, normalized like any observation. Per step:
//! - per point, `extractor.mlp`: Linear(C, 64) → LN → ReLU → Linear(64, 128) → LN → ReLU →
//!   Linear(128, 256) → LN → ReLU (xyz); xyzrgb has blocks 64/128/256/512 and no LN or ReLU after
//!   the 4th Linear; LN is LayerNorm with `use_layernorm`, else the identity;
//! - f = max over the N points (order-invariant);
//! - `extractor.final_projection`: Linear(·, out_channels), then LayerNorm with
//!   `final_norm = "layernorm"` (absent without `use_projection`, xyz only);
//! - `state_mlp`: Linear(D_s, 64) → ReLU → Linear(64, 64) (`state_mlp_size`);
//! - the step's feature [f ‖ state_mlp(s)]; the U-Net's global condition is the T_o features
//!   flattened, (B, T_o·F).
//!
//! Tokens are [`Seq`]s (features, frames, points): each Linear is one packed product over all the
//! B·T_o·N points.
use serde::Deserialize;

use crate::error::{Result, RuntimeError};
use crate::kernels::gemm::Exec;
use crate::layers::{Activation, LayerNorm, Linear, PackOptions};
use crate::tensor::Seq;
use crate::weights::Weights;

/// The norm after the final projection (`final_norm`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FinalNorm {
    Layernorm,
    None,
}

/// DP3's encoder arguments (`[policy.point_cloud.encoder]`), with DP3's defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointNetConfig {
    /// 3 (xyz) or 6 (xyzrgb).
    pub in_channels: usize,
    pub out_channels: usize,
    pub use_layernorm: bool,
    pub final_norm: FinalNorm,
    pub use_projection: bool,
    pub state_mlp_size: Vec<usize>,
}

impl Default for PointNetConfig {
    fn default() -> Self {
        Self { in_channels: 3, out_channels: 64, use_layernorm: true, final_norm: FinalNorm::Layernorm, use_projection: true, state_mlp_size: vec![64, 64] }
    }
}

/// The point cloud a policy sees (`[policy.point_cloud]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointCloudConfig {
    /// Points per observation step N.
    pub num_points: usize,
    pub encoder: PointNetConfig,
}

impl Default for PointCloudConfig {
    fn default() -> Self {
        Self { num_points: 512, encoder: PointNetConfig::default() }
    }
}

impl PointCloudConfig {
    fn blocks(&self) -> &'static [usize] {
        if self.encoder.in_channels == 6 {
            &[64, 128, 256, 512]
        } else {
            &[64, 128, 256]
        }
    }

    /// Features per observation step F.
    pub fn feature_dim(&self) -> usize {
        let e = &self.encoder;
        let points = if e.use_projection { e.out_channels } else { *self.blocks().last().unwrap_or(&0) };
        points + e.state_mlp_size.last().copied().unwrap_or(0)
    }

    /// The state width D_s of an observation vector of `obs_dim` values.
    pub fn state_dim(&self, obs_dim: usize) -> Result<usize> {
        match obs_dim.checked_sub(self.num_points * self.encoder.in_channels) {
            Some(ds) if ds > 0 => Ok(ds),
            _ => Err(RuntimeError::Config {
                key: "policy.point_cloud".into(),
                message: format!("an observation of {obs_dim} values cannot hold a state and {} points of {} channels", self.num_points, self.encoder.in_channels),
            }),
        }
    }

    /// Refuses arguments the encoder cannot be built with, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, message: String| Err(RuntimeError::Config { key: format!("policy.point_cloud.{key}"), message });
        let e = &self.encoder;
        if self.num_points == 0 {
            return bad("num_points", "must be at least 1".into());
        }
        if e.in_channels != 3 && e.in_channels != 6 {
            return bad("encoder.in_channels", format!("must be 3 (xyz) or 6 (xyzrgb), got {}", e.in_channels));
        }
        if !e.use_projection && e.in_channels == 6 {
            return bad("encoder.use_projection", "false is DP3's xyz encoder only".into());
        }
        if e.state_mlp_size.is_empty() || e.state_mlp_size.contains(&0) || e.out_channels == 0 {
            return bad("encoder.state_mlp_size", format!("must list positive widths, got {:?}", e.state_mlp_size));
        }
        Ok(())
    }
}

#[derive(Debug)]
struct PointLayer {
    linear: Linear,
    norm: Option<LayerNorm>,
    relu: bool,
}

/// DP3's encoder, loaded and packed.
#[derive(Debug)]
pub struct PointCloudEncoder {
    cfg: PointCloudConfig,
    state_dim: usize,
    layers: Vec<PointLayer>,
    projection: Option<(Linear, Option<LayerNorm>)>,
    state_mlp: Vec<Linear>,
}

impl PointCloudEncoder {
    /// Loads DP3's encoder (its names, at the root of `ws`: `extractor.*`, `state_mlp.*`) for
    /// observations of `obs_dim` values.
    pub fn load(ws: &mut Weights, cfg: &PointCloudConfig, obs_dim: usize, opt: PackOptions) -> Result<Self> {
        cfg.validate()?;
        let state_dim = cfg.state_dim(obs_dim)?;
        let e = &cfg.encoder;
        let blocks = cfg.blocks();
        let mut layers = Vec::new();
        let mut width = e.in_channels;
        for (i, &out) in blocks.iter().enumerate() {
            // Sequential indices: Linear at 3i, LayerNorm (or Identity) at 3i + 1, ReLU at 3i + 2.
            let last_rgb = e.in_channels == 6 && i + 1 == blocks.len();
            let linear = Linear::load(ws, &format!("extractor.mlp.{}", 3 * i), width, out, opt)?;
            let norm = if e.use_layernorm && !last_rgb { Some(LayerNorm::load(ws, &format!("extractor.mlp.{}", 3 * i + 1), out)?) } else { None };
            layers.push(PointLayer { linear, norm, relu: !last_rgb });
            width = out;
        }
        let projection = if e.use_projection {
            Some(match e.final_norm {
                FinalNorm::Layernorm => (
                    Linear::load(ws, "extractor.final_projection.0", width, e.out_channels, opt)?,
                    Some(LayerNorm::load(ws, "extractor.final_projection.1", e.out_channels)?),
                ),
                FinalNorm::None => (Linear::load(ws, "extractor.final_projection", width, e.out_channels, opt)?, None),
            })
        } else {
            None
        };
        // create_mlp: Linear, ReLU pairs, then the output Linear; the Linears at even indices.
        let mut widths = vec![state_dim];
        widths.extend(&e.state_mlp_size);
        let state_mlp = widths.windows(2).enumerate().map(|(i, w)| Linear::load(ws, &format!("state_mlp.{}", 2 * i), w[0], w[1], opt)).collect::<Result<_>>()?;
        Ok(Self { cfg: cfg.clone(), state_dim, layers, projection, state_mlp })
    }

    /// Features per observation step F.
    pub fn feature_dim(&self) -> usize {
        self.cfg.feature_dim()
    }

    /// The U-Net's global condition of normalized observation windows.
    ///
    /// # Shapes
    /// nobs (B, T_o, D_s + N·C) row-major → (B, T_o·F) row-major.
    pub fn condition(&self, nobs: &[f32], b: usize, to: usize, exec: &Exec) -> Result<Vec<f32>> {
        let (ds, n, c) = (self.state_dim, self.cfg.num_points, self.cfg.encoder.in_channels);
        let width = ds + n * c;
        let frames = b * to;
        if nobs.len() != frames * width {
            return Err(RuntimeError::Input(format!("point-cloud observations: {} values, expected B={b} x T_o={to} x ({ds} + {n}·{c})", nobs.len())));
        }
        // The points as (C, frames, N) and the states as (D_s, frames, 1).
        let mut x = Seq::zeros(c, frames, n);
        let mut state = Seq::zeros(ds, frames, 1);
        for (f, row) in nobs.chunks_exact(width).enumerate() {
            for (j, v) in row[..ds].iter().enumerate() {
                state.data[j * frames + f] = *v;
            }
            for (p, point) in row[ds..].chunks_exact(c).enumerate() {
                for (ch, v) in point.iter().enumerate() {
                    x.data[(ch * frames + f) * n + p] = *v;
                }
            }
        }
        for l in &self.layers {
            x = l.linear.forward_seq(&x, exec);
            let act = if l.relu { Activation::Relu } else { Activation::None };
            match &l.norm {
                Some(norm) => x = norm.forward(&x, act),
                None if l.relu => x.data.iter_mut().for_each(|v| *v = v.max(0.0)),
                None => {}
            }
        }
        // Max over the points: (width, frames, 1).
        let mut feat = Seq::zeros(x.c, frames, 1);
        for ch in 0..x.c {
            for f in 0..frames {
                feat.data[ch * frames + f] = x.row(ch, f).iter().copied().fold(f32::NEG_INFINITY, f32::max);
            }
        }
        if let Some((linear, norm)) = &self.projection {
            feat = linear.forward_seq(&feat, exec);
            if let Some(norm) = norm {
                feat = norm.forward(&feat, Activation::None);
            }
        }
        let last = self.state_mlp.len() - 1;
        for (i, l) in self.state_mlp.iter().enumerate() {
            state = l.forward_seq(&state, exec);
            if i < last {
                state.data.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
        // Per frame [f ‖ s]; frames are batch-major, so (frames, F) is (B, T_o·F).
        let both = feat.cat_channels(&state);
        let fd = both.c;
        let mut out = vec![0.0f32; frames * fd];
        for j in 0..fd {
            for f in 0..frames {
                out[f * fd + j] = both.data[j * frames + f];
            }
        }
        Ok(out)
    }
}
