//! Point-cloud observations of DP3 (Ze et al., "3D Diffusion Policy", RSS 2024): each
//! observation step's point cloud and robot state go through DP3's encoder ([`Dp3Encoder`]:
//! a PointNet over the points, a small MLP over the state) once per policy call, and the T_o
//! step features, flattened, are the U-Net's global condition.
//!
//! Layout: a point-cloud policy's observation vector per step is `[state (Ds) ‖ points (N·C)]`,
//! the N points (x, y, z[, r, g, b]) flattened point-major, so that the windows, batches,
//! receding-horizon queues and normalizer of the low-dimensional policies carry it unchanged.
//! The normalizer is DP3's: min-max per state dimension and per point *channel* (every point's
//! x shares one scale; [`point_cloud_normalizer`]), not per flattened value.
//!
//! For normalized observations (B, T_o, Ds + N·C):
//! - split into state (B·T_o, Ds) and points (B·T_o, N, C);
//! - features = [PointNet(points) ‖ state_mlp(state)] (B·T_o, 64 + 64 with DP3's defaults);
//! - condition = features reshaped to (B, T_o·128).
//!
//! Parameters live under `obs_encoder.*` with DP3's names (`obs_encoder.extractor.mlp.0.weight`,
//! `obs_encoder.state_mlp.0.weight`, …).
use serde::{Deserialize, Serialize};
use tch::nn::Path;
use tch::Tensor;

use crate::data::normalizer::{FieldNormalizer, LinearNormalizer, NormalizerError};
use crate::nn::{Dp3Encoder, PointNetConfig};

/// The point cloud a policy sees and its encoder (`[policy.point_cloud]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointCloudObsConfig {
    /// Points per observation step N (DP3: 512 or 1024).
    pub num_points: usize,
    /// DP3's encoder; `encoder.in_channels` is the point width C (3 xyz, 6 xyzrgb).
    pub encoder: PointNetConfig,
}

impl Default for PointCloudObsConfig {
    fn default() -> Self {
        Self { num_points: 512, encoder: PointNetConfig::default() }
    }
}

impl PointCloudObsConfig {
    /// Values per step taken by the points, N·C.
    pub fn point_values(&self) -> usize {
        self.num_points * self.encoder.in_channels.max(0) as usize
    }

    /// The state width Ds of an observation vector of `obs_dim` values.
    pub fn state_dim(&self, obs_dim: usize) -> Result<usize, PointCloudObsError> {
        match obs_dim.checked_sub(self.point_values()) {
            Some(ds) if ds > 0 => Ok(ds),
            _ => Err(PointCloudObsError::Layout { obs_dim, points: self.num_points, channels: self.encoder.in_channels }),
        }
    }
}

/// Errors of the point-cloud observation encoder.
#[derive(Debug, thiserror::Error)]
pub enum PointCloudObsError {
    #[error("policy.point_cloud: an observation of {obs_dim} values cannot hold a state and {points} points of {channels} channels (expected Ds + {points}·{channels} with Ds ≥ 1)")]
    Layout { obs_dim: usize, points: usize, channels: i64 },
    #[error("policy.point_cloud: {0}")]
    Config(String),
    #[error(transparent)]
    Nn(#[from] crate::nn::NnError),
    #[error(transparent)]
    Normalizer(#[from] NormalizerError),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

/// DP3's observation encoder over the flattened layout. See the [module docs](self).
#[derive(Debug)]
pub struct PointCloudObsEncoder {
    cfg: PointCloudObsConfig,
    state_dim: usize,
    encoder: Dp3Encoder,
}

impl PointCloudObsEncoder {
    /// Creates the encoder under `p` (the policy's `obs_encoder`) for `obs_dim`-wide observations.
    pub fn new(p: &Path, cfg: &PointCloudObsConfig, obs_dim: usize) -> Result<Self, PointCloudObsError> {
        if cfg.num_points == 0 {
            return Err(PointCloudObsError::Config("num_points must be at least 1".into()));
        }
        let state_dim = cfg.state_dim(obs_dim)?;
        let encoder = Dp3Encoder::new(p, &cfg.encoder, state_dim as i64)?;
        Ok(Self { cfg: cfg.clone(), state_dim, encoder })
    }

    pub fn config(&self) -> &PointCloudObsConfig {
        &self.cfg
    }

    /// Features per observation step.
    pub fn feature_dim(&self) -> i64 {
        self.encoder.feature_dim()
    }

    /// The U-Net's global condition for normalized observation windows.
    ///
    /// # Shapes
    /// (B, T_o, Ds + N·C) → (B, T_o·F), F = [`Self::feature_dim`].
    pub fn condition(&self, nobs: &Tensor) -> Result<Tensor, PointCloudObsError> {
        let s = nobs.size();
        let (ds, n, c) = (self.state_dim as i64, self.cfg.num_points as i64, self.cfg.encoder.in_channels);
        if s.len() != 3 || s[2] != ds + n * c {
            return Err(PointCloudObsError::Config(format!("observations: expected (B, T_o, {ds} + {n}·{c}), got {s:?}")));
        }
        let flat = nobs.f_reshape([s[0] * s[1], s[2]])?;
        let state = flat.f_narrow(1, 0, ds)?;
        let points = flat.f_narrow(1, ds, n * c)?.f_reshape([s[0] * s[1], n, c])?;
        Ok(self.encoder.forward(&points, &state)?.f_reshape([s[0], -1])?)
    }
}

/// DP3's `limits` normalizer for `[state ‖ points]` observations: the state dimensions fitted one
/// by one, the points per channel (min and max over every point of every frame), written out per
/// flattened value so that the policy's `obs` field normalizes the whole vector.
///
/// `obs` is row-major (frames, Ds + N·C).
pub fn point_cloud_normalizer(obs: &[f32], state_dim: usize, num_points: usize, channels: usize) -> Result<FieldNormalizer, NormalizerError> {
    let dim = state_dim + num_points * channels;
    let state: Vec<f32> = obs.chunks_exact(dim).flat_map(|r| r[..state_dim].iter().copied()).collect();
    let points: Vec<f32> = obs.chunks_exact(dim).flat_map(|r| r[state_dim..].iter().copied()).collect();
    let fs = FieldNormalizer::fit_limits("obs (state)", &state, state_dim)?;
    let fp = FieldNormalizer::fit_limits("obs (point cloud)", &points, channels)?;
    let join = |a: &[f32], b: &[f32]| -> Vec<f32> { a.iter().copied().chain((0..num_points).flat_map(|_| b.iter().copied())).collect() };
    Ok(FieldNormalizer {
        scale: join(&fs.scale, &fp.scale),
        offset: join(&fs.offset, &fp.offset),
        input_stats: crate::data::normalizer::InputStats {
            min: join(&fs.input_stats.min, &fp.input_stats.min),
            max: join(&fs.input_stats.max, &fp.input_stats.max),
            mean: join(&fs.input_stats.mean, &fp.input_stats.mean),
            std: join(&fs.input_stats.std, &fp.input_stats.std),
        },
    })
}

/// The whole normalizer of a point-cloud dataset: [`point_cloud_normalizer`] for `obs`, per
/// dimension for `action`.
pub fn point_cloud_dataset_normalizer(obs: &[f32], state_dim: usize, num_points: usize, channels: usize, action: &[f32], action_dim: usize) -> Result<LinearNormalizer, NormalizerError> {
    let mut n = LinearNormalizer::new();
    n.insert("obs", point_cloud_normalizer(obs, state_dim, num_points, channels)?);
    n.fit_field("action", action, action_dim)?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

    #[test]
    fn condition_encodes_each_step_from_its_state_and_points() {
        let _rng = crate::torch_rng_lock(); // draws initial weights or noise from the global generator
        let cfg = PointCloudObsConfig { num_points: 8, ..Default::default() };
        let vs = VarStore::new(Device::Cpu);
        let enc = PointCloudObsEncoder::new(&(vs.root() / "obs_encoder"), &cfg, 2 + 24).unwrap();
        let nobs = Tensor::randn([3, 2, 26], (Kind::Float, Device::Cpu));
        let c = enc.condition(&nobs).unwrap();
        assert_eq!(c.size(), [3, 256]);
        // Step 1 of sample 2 is the encoder on that step's own slices.
        let one = nobs.get(2).get(1);
        let f = enc.encoder.forward(&one.narrow(0, 2, 24).view([1, 8, 3]), &one.narrow(0, 0, 2).view([1, 2])).unwrap();
        assert!(c.get(2).narrow(0, 128, 128).allclose(&f.get(0), 1e-6, 1e-6, false));
        assert!(PointCloudObsEncoder::new(&vs.root(), &cfg, 24).unwrap_err().to_string().contains("Ds + 8·3"));
        assert!(enc.condition(&nobs.narrow(2, 0, 25)).is_err());
    }

    #[test]
    fn normalizer_shares_scales_across_points() {
        // 2 frames, state 1-d, 2 points of 3 channels.
        let obs = [0.0f32, 1., 2., 3., 4., 5., 6., 10.0, 7., 8., 9., 10., 11., 12.];
        let f = point_cloud_normalizer(&obs, 1, 2, 3).unwrap();
        assert_eq!(f.scale.len(), 7);
        // Channel x spans 1..10 over both points and frames: one scale 2/9 for both points.
        assert!((f.scale[1] - 2.0 / 9.0).abs() < 1e-6 && f.scale[1] == f.scale[4]);
        assert_eq!(f.input_stats.min[1], 1.0);
        assert_eq!(f.input_stats.max[4], 10.0);
        // The state is fitted on its own: 0..10.
        assert!((f.scale[0] - 0.2).abs() < 1e-6);
    }
}
