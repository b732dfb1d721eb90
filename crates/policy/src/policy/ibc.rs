//! IBC: implicit behaviour cloning with an energy-based model and derivative-free optimisation
//! (Florence et al., CoRL 2021, "Implicit Behavioral Cloning"), as diffusion_policy implements
//! it for its comparison (Chi et al., RSS 2023, §5; `policy/ibc_dfo_lowdim_policy.py`).
//!
//! # Model
//! An MLP scores an (observation window, action window) pair:
//! `f_θ(o, a) = dense_L(drop(relu(… drop(relu(dense_0([flat(o_{1..T_o}), flat(a_{1..T_a})])))))`,
//! with L = 4 hidden layers of width 1024 and Dropout 0.1. The score is a **logit**: the energy
//! is `E = −f_θ` and `p(a | o) ∝ exp(f_θ(o, a))` (diffusion_policy feeds `f_θ` straight into
//! `softmax` / `cross_entropy`; no sign flip).
//!
//! # Training (InfoNCE)
//! For each sample the positive is the normalized action window `a[T_o−1, T_o−1+T_a)` plus
//! N(0, 1e−4²) jitter; `train_n_neg` negatives are drawn uniformly in the normalized action
//! bounds (the normalizer's output min/max, [−1, 1] in `limits` mode). The loss is the cross
//! entropy with the positive at index 0:
//! `L = −log softmax([f(o, a⁺), f(o, a⁻_1), …, f(o, a⁻_N)])_0`.
//!
//! # Inference (derivative-free optimisation)
//! Start from `pred_n_samples` uniform samples in the bounds. "andy" variant (the default):
//! for `i < pred_n_iter − 1`: compute `p = softmax(f(o, ·))`, resample with replacement from p,
//! add N(0, 0.03²); after the last iteration's softmax, draw one sample from p (no clamping).
//! "kevin" variant: `pred_n_iter` rounds of resample + noise + clamp to the bounds, then the
//! arg-max of the final softmax. The noise std is constant (3e-2) in both.
//!
//! Push-T windows in diffusion_policy's IBC configs: `horizon 2, n_obs_steps 2,
//! n_action_steps 1`. Parameter paths equal its state dict (`dense0.*` … `dense4.*`, plus
//! `normalizer.params_dict.{obs,action}.*`).
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use super::diffusion::ActionChunk;
use super::lstm_gmm::{sample_categorical, std_normal_cdf};
use super::model::PolicyModel;
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::NoiseSource;
use crate::nn::Linear;

/// IBC hyper-parameters, the `[policy.ibc]` table (the windows are set from `[policy]`; defaults: diffusion_policy's Push-T IBC-DFO settings).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IbcConfig {
    /// Sampled window length T (≥ n_obs_steps − 1 + n_action_steps): 2.
    #[serde(skip)]
    pub horizon: usize,
    /// Observation frames T_o: 2.
    #[serde(skip)]
    pub n_obs_steps: usize,
    /// Actions per prediction T_a (the scored window `[T_o−1, T_o−1+T_a)`): 1.
    #[serde(skip)]
    pub n_action_steps: usize,
    /// Width of the hidden layers: 1024.
    pub hidden_dim: usize,
    /// Number of hidden Linear+ReLU+Dropout layers: 4 (`dense0`…`dense3`).
    pub num_hidden_layers: usize,
    /// Dropout probability after every hidden layer: 0.1.
    pub dropout: f64,
    /// Uniform negatives per positive in training: 1024.
    pub train_n_neg: usize,
    /// Std of the jitter added to the positive (normalized units): 1e-4.
    pub positive_noise_std: f64,
    /// DFO iterations: 5.
    pub pred_n_iter: usize,
    /// DFO population size: 1024.
    pub pred_n_samples: usize,
    /// Std of the resampling noise (normalized units), constant over iterations: 3e-2.
    pub resample_std: f64,
    /// Kevin's DFO (clamp each round, arg-max at the end) instead of Andy's: false.
    pub kevin_inference: bool,
}

impl Default for IbcConfig {
    fn default() -> Self {
        Self {
            horizon: 2,
            n_obs_steps: 2,
            n_action_steps: 1,
            hidden_dim: 1024,
            num_hidden_layers: 4,
            dropout: 0.1,
            train_n_neg: 1024,
            positive_noise_std: 1e-4,
            pred_n_iter: 5,
            pred_n_samples: 1024,
            resample_std: 3e-2,
            kevin_inference: false,
        }
    }
}

impl IbcConfig {
    /// Checks the values that would otherwise fail deep inside libtorch.
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.n_obs_steps >= 1 && self.n_action_steps >= 1, "ibc n_obs_steps and n_action_steps must be ≥ 1");
        anyhow::ensure!(
            self.horizon >= self.n_obs_steps - 1 + self.n_action_steps,
            "ibc.horizon {} must be ≥ n_obs_steps − 1 + n_action_steps = {}",
            self.horizon,
            self.n_obs_steps - 1 + self.n_action_steps
        );
        anyhow::ensure!(self.hidden_dim >= 1 && self.num_hidden_layers >= 1, "ibc hidden_dim and num_hidden_layers must be ≥ 1");
        anyhow::ensure!((0.0..1.0).contains(&self.dropout), "ibc.dropout must be in [0, 1), got {}", self.dropout);
        anyhow::ensure!(self.train_n_neg >= 1, "ibc.train_n_neg must be ≥ 1");
        anyhow::ensure!(self.pred_n_iter >= 1 && self.pred_n_samples >= 1, "ibc pred_n_iter and pred_n_samples must be ≥ 1");
        for (n, v) in [("positive_noise_std", self.positive_noise_std), ("resample_std", self.resample_std)] {
            anyhow::ensure!(v.is_finite() && v >= 0.0, "ibc.{n} must be finite and ≥ 0, got {v}");
        }
        Ok(())
    }
}

/// The IBC policy: energy MLP and normalizer.
pub struct IbcPolicy {
    pub cfg: IbcConfig,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub vs: VarStore,
    layers: Vec<Linear>,
    pub normalizer: LinearNormalizer,
    training: bool,
}

impl IbcPolicy {
    /// Builds the energy MLP for `obs_dim`/`action_dim` data with fresh weights.
    pub fn new(
        cfg: &IbcConfig,
        obs_dim: usize,
        action_dim: usize,
        normalizer: LinearNormalizer,
        device: Device,
    ) -> anyhow::Result<Self> {
        cfg.validate()?;
        super::model::check_data_dims(obs_dim, action_dim, &normalizer)?;
        let vs = VarStore::new(device);
        let input = (obs_dim * cfg.n_obs_steps + action_dim * cfg.n_action_steps) as i64;
        let hid = cfg.hidden_dim as i64;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers + 1);
        for i in 0..=cfg.num_hidden_layers {
            let (fan_in, out) = (if i == 0 { input } else { hid }, if i == cfg.num_hidden_layers { 1 } else { hid });
            layers.push(Linear::new(&(vs.root() / format!("dense{i}")), fan_in, out)?);
        }
        Ok(Self { cfg: cfg.clone(), obs_dim, action_dim, vs, layers, normalizer, training: true })
    }

    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Number of trainable parameters.
    pub fn num_params(&self) -> i64 {
        self.vs.trainable_variables().iter().map(|t| t.numel() as i64).sum()
    }

    /// Dropout in [`Self::compute_loss`] on (true, the default) or off (validation losses).
    /// Inference never uses dropout.
    pub fn set_training(&mut self, on: bool) {
        self.training = on;
    }

    /// The normalized action bounds (the normalizer's output min/max per dimension).
    ///
    /// # Shapes
    /// - returns (lo, hi), each (Da,)
    pub fn action_bounds(&self) -> anyhow::Result<(Tensor, Tensor)> {
        let f = self.normalizer.field("action")?;
        let dev = self.device();
        let t = |v: &[f32]| -> anyhow::Result<Tensor> { Ok(Tensor::f_from_slice(v)?.f_to_device(dev)?) };
        let a = self.normalizer.normalize("action", &t(&f.input_stats.min)?)?;
        let b = self.normalizer.normalize("action", &t(&f.input_stats.max)?)?;
        Ok((a.f_minimum(&b)?, a.f_maximum(&b)?))
    }

    /// Logits `f_θ(o, a)` (= −energy) of N candidate action windows per observation window;
    /// `train` turns dropout on.
    ///
    /// # Shapes
    /// - `nobs`: (B, T_o, Do), normalized; `nactions`: (B, N, T_a, Da), normalized
    /// - returns (B, N)
    pub fn logits(&self, nobs: &Tensor, nactions: &Tensor, train: bool) -> anyhow::Result<Tensor> {
        let (so, sa) = (nobs.size(), nactions.size());
        let (to, ta) = (self.cfg.n_obs_steps as i64, self.cfg.n_action_steps as i64);
        anyhow::ensure!(
            so.len() == 3 && so[1] == to && so[2] == self.obs_dim as i64,
            "nobs must be (B, {to}, {}), got {so:?}",
            self.obs_dim
        );
        anyhow::ensure!(
            sa.len() == 4 && sa[0] == so[0] && sa[2] == ta && sa[3] == self.action_dim as i64,
            "nactions must be (B = {}, N, {ta}, {}), got {sa:?}",
            so[0],
            self.action_dim
        );
        let (b, n) = (sa[0], sa[1]);
        let s = nobs.f_reshape([b, 1, -1])?.f_expand([b, n, to * self.obs_dim as i64], false)?;
        let x = Tensor::f_cat(&[s, nactions.f_reshape([b, n, -1])?], -1)?.f_reshape([b * n, -1])?;
        let last = self.layers.len() - 1;
        let mut x = x.f_to_kind(Kind::Float)?;
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if i < last {
                x = x.f_relu()?.f_dropout(self.cfg.dropout, train)?;
            }
        }
        Ok(x.f_reshape([b, n])?)
    }

    /// InfoNCE training loss for a batch of raw windows.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw
    /// - `action`: (B, ≥T_o−1+T_a, Da), raw
    /// - returns a scalar
    pub fn compute_loss(&self, obs: &Tensor, action: &Tensor) -> anyhow::Result<Tensor> {
        let (to, ta) = (self.cfg.n_obs_steps as i64, self.cfg.n_action_steps as i64);
        let (so, sa) = (obs.size(), action.size());
        anyhow::ensure!(
            so.len() == 3 && so[1] >= to && so[2] == self.obs_dim as i64,
            "obs must be (B, ≥{to}, {}), got {so:?}",
            self.obs_dim
        );
        anyhow::ensure!(
            sa.len() == 3 && sa[0] == so[0] && sa[1] >= to - 1 + ta && sa[2] == self.action_dim as i64,
            "action must be (B = {}, ≥{}, {}), got {sa:?}",
            so[0],
            to - 1 + ta,
            self.action_dim
        );
        let b = so[0];
        let nobs = self.normalizer.normalize("obs", &obs.f_narrow(1, 0, to)?)?;
        let pos = self.normalizer.normalize("action", &action.f_narrow(1, to - 1, ta)?)?;
        let pos = pos.f_add(&pos.f_randn_like()?.f_mul_scalar(self.cfg.positive_noise_std)?)?;
        let (lo, hi) = self.action_bounds()?;
        let da = self.action_dim as i64;
        let nneg = self.cfg.train_n_neg as i64;
        let u = Tensor::f_rand([b, nneg, ta, da], (Kind::Float, pos.device()))?;
        let neg = u.f_mul(&hi.f_sub(&lo)?)?.f_add(&lo)?;
        let samples = Tensor::f_cat(&[pos.f_unsqueeze(1)?, neg], 1)?; // (B, 1 + N, Ta, Da)
        let logits = self.logits(&nobs, &samples, self.training)?;
        let labels = Tensor::f_zeros([b], (Kind::Int64, logits.device()))?;
        Ok(logits.f_cross_entropy_loss(&labels, None::<Tensor>, tch::Reduction::Mean, -100, 0.0)?)
    }

    /// Derivative-free optimisation of the energy for a batch of raw observation windows.
    /// All randomness (initial uniforms, resampling, jitter) comes from `noise`.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥T_o, Do), raw; the first T_o frames are used
    /// - returns `action` = `action_pred` (B, T_a, Da), raw
    pub fn predict_action(
        &self,
        obs: &Tensor,
        _num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<ActionChunk> {
        let _guard = tch::no_grad_guard();
        let to = self.cfg.n_obs_steps as i64;
        let so = obs.size();
        anyhow::ensure!(
            so.len() == 3 && so[0] >= 1 && so[1] >= to && so[2] == self.obs_dim as i64,
            "obs must be (B, ≥{to}, {}), got {so:?}",
            self.obs_dim
        );
        let nobs = self.normalizer.normalize("obs", &obs.f_narrow(1, 0, to)?)?;
        let (b, n) = (so[0], self.cfg.pred_n_samples as i64);
        let (ta, da) = (self.cfg.n_action_steps as i64, self.action_dim as i64);
        let dev = nobs.device();
        let (lo, hi) = self.action_bounds()?;
        let shape = [b, n, ta, da];
        let u = std_normal_cdf(&noise.randn(&shape, Kind::Float, dev)?)?;
        let mut samples = u.f_mul(&hi.f_sub(&lo)?)?.f_add(&lo)?;
        let gather = |samples: &Tensor, idx: &Tensor| -> anyhow::Result<Tensor> {
            let k = idx.size()[1];
            let flat = samples.f_reshape([b, n, ta * da])?;
            let ix = idx.f_unsqueeze(-1)?.f_expand([b, k, ta * da], false)?;
            Ok(flat.f_gather(1, &ix, false)?.f_reshape([b, k, ta, da])?)
        };
        let std = self.cfg.resample_std;
        let naction = if self.cfg.kevin_inference {
            for _ in 0..self.cfg.pred_n_iter {
                let probs = self.logits(&nobs, &samples, false)?.f_softmax(-1, Kind::Float)?;
                let idx = sample_categorical(&probs, n, noise)?;
                let jitter = noise.randn(&shape, Kind::Float, dev)?.f_mul_scalar(std)?;
                samples = gather(&samples, &idx)?.f_add(&jitter)?.f_clamp_tensor(Some(&lo), Some(&hi))?;
            }
            let best = self.logits(&nobs, &samples, false)?.f_argmax(-1, true)?; // (B, 1)
            gather(&samples, &best)?.f_squeeze_dim(1)?
        } else {
            let mut probs = None;
            for i in 0..self.cfg.pred_n_iter {
                let p = self.logits(&nobs, &samples, false)?.f_softmax(-1, Kind::Float)?;
                if i + 1 < self.cfg.pred_n_iter {
                    let idx = sample_categorical(&p, n, noise)?;
                    let jitter = noise.randn(&shape, Kind::Float, dev)?.f_mul_scalar(std)?;
                    samples = gather(&samples, &idx)?.f_add(&jitter)?;
                }
                probs = Some(p);
            }
            let probs = probs.ok_or_else(|| anyhow::anyhow!("pred_n_iter must be ≥ 1"))?;
            let idx = sample_categorical(&probs, 1, noise)?;
            gather(&samples, &idx)?.f_squeeze_dim(1)?
        };
        let action = self.normalizer.unnormalize("action", &naction)?;
        Ok(ActionChunk { action_pred: action.shallow_clone(), action })
    }
}

impl PolicyModel for IbcPolicy {
    super::model::weights_in_fields!();
    super::model::without_images!(IbcPolicy);
    fn set_training(&mut self, on: bool) {
        IbcPolicy::set_training(self, on)
    }
}
