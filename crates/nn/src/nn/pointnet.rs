//! DP3's point-cloud encoder (Ze et al., "3D Diffusion Policy", RSS 2024, §3.1): a compact
//! PointNet (Qi et al., CVPR 2017) without the T-Nets, plus a small MLP for the robot state, as
//! `DP3Encoder` in `diffusion_policy_3d/model/vision/pointnet_extractor.py`.
//!
//! For a point cloud P (B, N, C), C = 3 (xyz) or 6 (xyzrgb), and a state s (B, Ds):
//! - per point, `mlp`: Linear(C, 64) → LN → ReLU → Linear(64, 128) → LN → ReLU →
//!   Linear(128, 256) → LN → ReLU (xyz, `PointNetEncoderXYZ`); the xyzrgb variant
//!   (`PointNetEncoderXYZRGB`) has blocks 64/128/256/512 and no LN or ReLU after the 4th
//!   Linear. LN is LayerNorm with `use_layernorm`, otherwise the identity;
//! - a max-pool over the N points: f = max_n mlp(P)[n] (order-invariant);
//! - `final_projection`: Linear(·, out_channels), then LayerNorm with `final_norm = layernorm`
//!   (the identity without `use_projection`, xyz only);
//! - `state_mlp`: Linear(Ds, 64) → ReLU → Linear(64, 64) (`create_mlp(Ds, 64, [64], ReLU)`);
//! - output [f ‖ state_mlp(s)], out_channels + 64 wide (128 with DP3's defaults).
//!
//! Parameter names are DP3's state-dict names below the encoder: `extractor.mlp.{0,1,3,4,6,7}.*`
//! (xyzrgb adds `extractor.mlp.9.*`), `extractor.final_projection.{0,1}.*` (or
//! `extractor.final_projection.*` without the norm), `state_mlp.{0,2}.*`.
//!
//! ```
//! use diffpolicy_nn::nn::{Dp3Encoder, PointNetConfig};
//! let vs = tch::nn::VarStore::new(tch::Device::Cpu);
//! let enc = Dp3Encoder::new(&(vs.root() / "obs_encoder"), &PointNetConfig::default(), 2).unwrap();
//! let points = tch::Tensor::rand([4, 512, 3], (tch::Kind::Float, tch::Device::Cpu));
//! let state = tch::Tensor::rand([4, 2], (tch::Kind::Float, tch::Device::Cpu));
//! assert_eq!(enc.forward(&points, &state).unwrap().size(), [4, 128]);
//! ```
use serde::{Deserialize, Serialize};
use tch::nn::Path;
use tch::Tensor;

use super::layers::{LayerNorm, Linear};
use super::{check_rank, NnError};

/// The normalization after the final projection (`final_norm`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FinalNorm {
    Layernorm,
    None,
}

/// DP3's point-cloud encoder settings (`pointcloud_encoder_cfg` with `state_mlp_size`), defaults
/// as `config/dp3.yaml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointNetConfig {
    /// 3 (xyz, `PointNetEncoderXYZ`) or 6 (xyzrgb, `PointNetEncoderXYZRGB`, DP3's `use_pc_color`).
    pub in_channels: i64,
    /// Width of the point-cloud feature (`out_channels`, 64).
    pub out_channels: i64,
    /// LayerNorm after each per-point Linear (true).
    pub use_layernorm: bool,
    /// Norm after the projection (`layernorm`).
    pub final_norm: FinalNorm,
    /// The final projection; without it the feature is the pooled 256 (xyz only).
    pub use_projection: bool,
    /// The state MLP's widths (`state_mlp_size`, [64, 64]): hidden layers then the output.
    pub state_mlp_size: Vec<i64>,
}

impl Default for PointNetConfig {
    fn default() -> Self {
        Self { in_channels: 3, out_channels: 64, use_layernorm: true, final_norm: FinalNorm::Layernorm, use_projection: true, state_mlp_size: vec![64, 64] }
    }
}

impl PointNetConfig {
    fn blocks(&self) -> &'static [i64] {
        if self.in_channels == 6 { &[64, 128, 256, 512] } else { &[64, 128, 256] }
    }

    /// Width of the point-cloud feature alone.
    pub fn point_feature_dim(&self) -> i64 {
        if self.use_projection { self.out_channels } else { *self.blocks().last().unwrap_or(&0) }
    }

    /// Width of the encoder's output per observation step: point features + state features.
    pub fn feature_dim(&self) -> i64 {
        self.point_feature_dim() + self.state_mlp_size.last().copied().unwrap_or(0)
    }

    fn validate(&self) -> Result<(), NnError> {
        if self.in_channels != 3 && self.in_channels != 6 {
            return Err(NnError::Config(format!("point cloud in_channels must be 3 (xyz) or 6 (xyzrgb), got {}", self.in_channels)));
        }
        if !self.use_projection && self.in_channels == 6 {
            return Err(NnError::Config("use_projection = false is DP3's xyz encoder only (in_channels = 3)".into()));
        }
        if self.state_mlp_size.is_empty() || self.state_mlp_size.iter().any(|&w| w <= 0) {
            return Err(NnError::Config(format!("state_mlp_size must list positive widths, got {:?}", self.state_mlp_size)));
        }
        Ok(())
    }
}

/// One per-point layer of the PointNet MLP: Linear, optional LayerNorm, optional ReLU.
#[derive(Debug)]
struct PointLayer {
    linear: Linear,
    norm: Option<LayerNorm>,
    relu: bool,
}

/// `PointNetEncoderXYZ` / `PointNetEncoderXYZRGB`: per-point MLP, max-pool, projection.
#[derive(Debug)]
pub struct PointNetEncoder {
    layers: Vec<PointLayer>,
    projection: Option<(Linear, Option<LayerNorm>)>,
    in_channels: i64,
}

impl PointNetEncoder {
    /// Creates the encoder under `p` (DP3's `extractor`).
    pub fn new(p: &Path, cfg: &PointNetConfig) -> Result<Self, NnError> {
        cfg.validate()?;
        let mlp = p / "mlp";
        let blocks = cfg.blocks();
        let mut layers = Vec::new();
        let mut width = cfg.in_channels;
        for (i, &out) in blocks.iter().enumerate() {
            // Sequential indices: Linear at 3i, LN (or Identity) at 3i + 1, ReLU at 3i + 2.
            let last_rgb = cfg.in_channels == 6 && i == blocks.len() - 1;
            let linear = Linear::new(&(&mlp / (3 * i)), width, out)?;
            let norm = if cfg.use_layernorm && !last_rgb { Some(LayerNorm::new(&(&mlp / (3 * i + 1)), out)?) } else { None };
            layers.push(PointLayer { linear, norm, relu: !last_rgb });
            width = out;
        }
        let projection = if cfg.use_projection {
            let fp = p / "final_projection";
            Some(match cfg.final_norm {
                FinalNorm::Layernorm => (Linear::new(&(&fp / 0), width, cfg.out_channels)?, Some(LayerNorm::new(&(&fp / 1), cfg.out_channels)?)),
                FinalNorm::None => (Linear::new(&fp, width, cfg.out_channels)?, None),
            })
        } else {
            None
        };
        Ok(Self { layers, projection, in_channels: cfg.in_channels })
    }

    /// # Shapes
    /// (B, N, C) → (B, out_channels).
    pub fn forward(&self, points: &Tensor) -> Result<Tensor, NnError> {
        let size = check_rank(points, "point_cloud", 3, "(B, N, C)")?;
        if size[2] != self.in_channels || size[1] == 0 {
            return Err(NnError::Shape { name: "point_cloud", expected: format!("(B, N ≥ 1, {})", self.in_channels), got: size });
        }
        let mut x = points.shallow_clone();
        for l in &self.layers {
            x = l.linear.forward(&x)?;
            if let Some(n) = &l.norm {
                x = n.forward(&x)?;
            }
            if l.relu {
                x = x.f_relu()?;
            }
        }
        let (mut x, _) = x.f_max_dim(1, false)?;
        if let Some((linear, norm)) = &self.projection {
            x = linear.forward(&x)?;
            if let Some(n) = norm {
                x = n.forward(&x)?;
            }
        }
        Ok(x)
    }
}

/// `DP3Encoder`: the point-cloud encoder (`extractor`) beside the state MLP (`state_mlp`).
#[derive(Debug)]
pub struct Dp3Encoder {
    pub extractor: PointNetEncoder,
    state_mlp: Vec<Linear>,
    state_dim: i64,
    cfg: PointNetConfig,
}

impl Dp3Encoder {
    /// Creates the encoder under `p` (the policy's `obs_encoder`) for a `state_dim`-wide state.
    pub fn new(p: &Path, cfg: &PointNetConfig, state_dim: i64) -> Result<Self, NnError> {
        if state_dim <= 0 {
            return Err(NnError::Config(format!("the DP3 state MLP needs a state (agent_pos) of positive width, got {state_dim}")));
        }
        let extractor = PointNetEncoder::new(&(p / "extractor"), cfg)?;
        // create_mlp: Linear, ReLU pairs, then the output Linear; Linears at even indices.
        let sm = p / "state_mlp";
        let mut widths = vec![state_dim];
        widths.extend(&cfg.state_mlp_size);
        let state_mlp = widths.windows(2).enumerate().map(|(i, w)| Linear::new(&(&sm / (2 * i)), w[0], w[1])).collect::<Result<Vec<_>, _>>()?;
        Ok(Self { extractor, state_mlp, state_dim, cfg: cfg.clone() })
    }

    pub fn config(&self) -> &PointNetConfig {
        &self.cfg
    }

    /// Features per observation step.
    pub fn feature_dim(&self) -> i64 {
        self.cfg.feature_dim()
    }

    /// # Shapes
    /// points (B, N, C), state (B, Ds) → (B, out_channels + 64).
    pub fn forward(&self, points: &Tensor, state: &Tensor) -> Result<Tensor, NnError> {
        let s = check_rank(state, "agent_pos", 2, "(B, Ds)")?;
        if s[1] != self.state_dim || s[0] != points.size().first().copied().unwrap_or(-1) {
            return Err(NnError::Shape { name: "agent_pos", expected: format!("(B, {}) with the point cloud's B", self.state_dim), got: s });
        }
        let f = self.extractor.forward(points)?;
        let mut h = state.shallow_clone();
        for (i, l) in self.state_mlp.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.state_mlp.len() {
                h = h.f_relu()?;
            }
        }
        Ok(Tensor::f_cat(&[f, h], -1)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

    fn names(vs: &VarStore) -> Vec<String> {
        let mut v: Vec<String> = vs.variables().into_keys().collect();
        v.sort();
        v
    }

    #[test]
    fn names_are_dp3s() {
        let _rng = crate::torch_rng_lock(); // draws initial weights or noise from the global generator
        let vs = VarStore::new(Device::Cpu);
        let _e = Dp3Encoder::new(&(vs.root() / "obs_encoder"), &PointNetConfig::default(), 2).unwrap();
        let n = names(&vs);
        for k in ["extractor.mlp.0.weight", "extractor.mlp.1.weight", "extractor.mlp.3.bias", "extractor.mlp.4.weight", "extractor.mlp.6.weight", "extractor.mlp.7.bias", "extractor.final_projection.0.weight", "extractor.final_projection.1.weight", "state_mlp.0.weight", "state_mlp.2.bias"] {
            assert!(n.contains(&format!("obs_encoder.{k}")), "{k} missing from {n:?}");
        }
        assert_eq!(n.len(), 20, "{n:?}");
        let vs = VarStore::new(Device::Cpu);
        let _e = Dp3Encoder::new(&(vs.root() / "obs_encoder"), &PointNetConfig { in_channels: 6, ..Default::default() }, 2).unwrap();
        let n = names(&vs);
        assert!(n.contains(&"obs_encoder.extractor.mlp.9.weight".to_string()));
        assert!(!n.iter().any(|k| k.starts_with("obs_encoder.extractor.mlp.10")), "no LN after the 4th Linear");
    }

    #[test]
    fn pooling_is_permutation_invariant_and_max() {
        let _rng = crate::torch_rng_lock(); // draws initial weights or noise from the global generator
        let vs = VarStore::new(Device::Cpu);
        let e = PointNetEncoder::new(&vs.root(), &PointNetConfig::default()).unwrap();
        let p = Tensor::randn([3, 50, 3], (Kind::Float, Device::Cpu));
        let perm = Tensor::randperm(50, (Kind::Int64, Device::Cpu));
        let a = e.forward(&p).unwrap();
        let b = e.forward(&p.index_select(1, &perm)).unwrap();
        assert!(a.allclose(&b, 1e-6, 1e-6, false));
        // Repeating points changes nothing (a max, not a mean).
        let c = e.forward(&Tensor::cat(&[&p, &p.narrow(1, 0, 10)], 1)).unwrap();
        assert!(a.allclose(&c, 1e-6, 1e-6, false));
        assert!(e.forward(&p.narrow(2, 0, 2)).unwrap_err().to_string().contains("(B, N ≥ 1, 3)"));
        assert!(PointNetEncoder::new(&vs.root(), &PointNetConfig { in_channels: 4, ..Default::default() }).is_err());
    }
}
