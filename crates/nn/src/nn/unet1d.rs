//! `ConditionalUnet1D`: Diffusion Policy's noise-prediction network (Chi et al., RSS 2023), a 1-D
//! temporal U-Net (Ronneberger et al. 2015; after Janner et al. 2022) over the action sequence,
//! conditioned on the diffusion step and the observation features through FiLM (Perez et al. 2018).
//!
//! With `in_out` the consecutive pairs of `[input_dim] + down_dims` and L = len(down_dims):
//! - cond = [MLP(SinEmb(k)) ‖ global_cond], MLP = Linear(dsed, 4·dsed) → Mish → Linear(4·dsed, dsed)
//!   (`diffusion_step_encoder.{1,3}`), so cond_dim = dsed + global_cond_dim;
//! - with `stop_time_cond` (the Consistency Policy student, Prasad et al., RSS 2024, the reference's
//!   `CTMConditionalUnet1D`): cond = [MLP(SinEmb(t)) ‖ MLP(SinEmb(s)) ‖ global_cond], one shared
//!   step encoder applied to both the time t and the stop time s, so cond_dim = 2·dsed +
//!   global_cond_dim and only the FiLM `cond_encoder.1.weight` widths change (every key is the
//!   same; see [`crate::consistency::warm_start`]). Such a network runs through
//!   [`ConditionalUnet1D::forward_with_stop_time`] only;
//! - down level i (`down_modules.i`): ResBlock(dᵢₙ, dₒᵤₜ) → ResBlock(dₒᵤₜ, dₒᵤₜ) → skip → Downsample1d
//!   (the last level has no downsampling);
//! - middle (`mid_modules.{0,1}`): 2 × ResBlock(d_{L−1}, d_{L−1});
//! - up level j (`up_modules.j`), for (dᵢₙ, dₒᵤₜ) in reversed(in_out[1:]): x ← [x ‖ skip] (x first)
//!   → ResBlock(2·dₒᵤₜ, dᵢₙ) → ResBlock(dᵢₙ, dᵢₙ) → Upsample1d (every up level upsamples: the
//!   reference's "is_last" test never fires). The skips are popped last-first, so the first down
//!   level's skip is never used — exactly as in the reference;
//! - `final_conv`: Conv1dBlock(d₀, d₀, k, **8 groups**) → Conv1d(d₀, input_dim, 1).
//!
//! T is halved L−1 times and doubled back, so the horizon must be divisible by 2^(L−1).
//! Parameter names equal `diffusion_policy`'s `state_dict()` keys when built at the root of a
//! `VarStore` (prefix them with `model.` for a policy checkpoint).
//!
//! ```
//! use diffpolicy_nn::nn::{ConditionalUnet1D, ConditionalUnet1DConfig};
//! use tch::{nn::VarStore, Device, Kind, Tensor};
//!
//! let mut cfg = ConditionalUnet1DConfig::new(2, Some(10));
//! cfg.diffusion_step_embed_dim = 16;
//! cfg.down_dims = vec![16, 32];
//! cfg.kernel_size = 5;
//! cfg.cond_predict_scale = true;
//! let vs = VarStore::new(Device::Cpu);
//! let net = ConditionalUnet1D::new(&vs.root(), &cfg)?;
//! let sample = Tensor::randn([4, 8, 2], (Kind::Float, Device::Cpu)); // (B, T, Da)
//! let t = Tensor::from_slice(&[0i64, 5, 50, 99]);                      // (B,)
//! let obs = Tensor::randn([4, 10], (Kind::Float, Device::Cpu));       // (B, G)
//! let eps = net.forward(&sample, &t, Some(&obs))?;
//! assert_eq!(eps.size(), vec![4, 8, 2]);
//! assert!(vs.variables().contains_key("down_modules.0.0.blocks.0.block.0.weight"));
//! // T = 7 is not divisible by 2^(2−1): a clear error, not a libtorch crash.
//! assert!(net.forward(&Tensor::zeros([4, 7, 2], (Kind::Float, Device::Cpu)), &t, Some(&obs)).is_err());
//! # Ok::<(), diffpolicy_nn::nn::NnError>(())
//! ```
use super::conv1d_block::{Conv1dBlock, Downsample1d, Upsample1d};
use super::embedding::{broadcast_timestep, SinusoidalPosEmb};
use super::layers::{Conv1d, Linear};
use super::residual_block::ConditionalResidualBlock1D;
use super::{check_rank, NnError};
use serde::{Deserialize, Serialize};
use tch::nn::Path;
use tch::Tensor;

fn default_dsed() -> i64 {
    256
}
fn default_down_dims() -> Vec<i64> {
    vec![256, 512, 1024]
}
fn default_kernel_size() -> i64 {
    3
}
fn default_n_groups() -> i64 {
    8
}

/// The constructor arguments of `diffusion_policy`'s `ConditionalUnet1D`, with its defaults.
/// Field names are the reference's keyword names (and the fixtures' JSON keys).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConditionalUnet1DConfig {
    /// Channels of the denoised sequence (the action dimension, or action + obs when inpainting).
    pub input_dim: i64,
    /// Per-step local conditioning channels (`obs_as_local_cond`); `None` by default.
    #[serde(default)]
    pub local_cond_dim: Option<i64>,
    /// Global conditioning width (flattened observation features); `None` by default.
    #[serde(default)]
    pub global_cond_dim: Option<i64>,
    /// Width of the diffusion-step embedding (default 256).
    #[serde(default = "default_dsed")]
    pub diffusion_step_embed_dim: i64,
    /// Channel widths of the U-Net levels (default [256, 512, 1024]).
    #[serde(default = "default_down_dims")]
    pub down_dims: Vec<i64>,
    /// Convolution kernel size (default 3; odd).
    #[serde(default = "default_kernel_size")]
    pub kernel_size: i64,
    /// GroupNorm groups in the residual blocks (default 8; `final_conv` always uses 8).
    #[serde(default = "default_n_groups")]
    pub n_groups: i64,
    /// FiLM with scale and bias (true) or bias only (false, the default).
    #[serde(default)]
    pub cond_predict_scale: bool,
    /// Condition on a stop time s as well as the time t (the Consistency Policy student):
    /// cond = [emb(t) ‖ emb(s) ‖ global_cond]. Default false; only written out when set, so
    /// existing configs serialize (and hash) as before.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub stop_time_cond: bool,
    /// Dropout probability inside every residual block, active in training mode only (Consistency
    /// Policy's `diffusion_unet_with_dropout`, 0.2 for its student). Default 0 (diffusion_policy's
    /// network, which has none); only written out when set, so existing configs hash as before.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub dropout: f64,
}

fn is_zero(p: &f64) -> bool {
    *p == 0.0
}

impl Default for ConditionalUnet1DConfig {
    /// The reference defaults with the data-dependent widths unset (filled in from the data).
    fn default() -> Self {
        Self::new(0, None)
    }
}

impl ConditionalUnet1DConfig {
    /// The reference defaults for the given input and global-conditioning widths.
    pub fn new(input_dim: i64, global_cond_dim: Option<i64>) -> Self {
        Self {
            input_dim,
            local_cond_dim: None,
            global_cond_dim,
            diffusion_step_embed_dim: default_dsed(),
            down_dims: default_down_dims(),
            kernel_size: default_kernel_size(),
            n_groups: default_n_groups(),
            cond_predict_scale: false,
            stop_time_cond: false,
            dropout: 0.0,
        }
    }

    /// The Push-T low-dim policy's network: action 2, 2 obs steps × 20 features as global
    /// conditioning, dims 256/512/1024, kernel 5, FiLM scale, with the given step-embedding width
    /// (`diffusion_policy`'s yaml uses 128; the constructor default is 256).
    pub fn pusht_lowdim(diffusion_step_embed_dim: i64) -> Self {
        Self { diffusion_step_embed_dim, kernel_size: 5, cond_predict_scale: true, ..Self::new(2, Some(40)) }
    }

    /// The width of the FiLM conditioning vector: dsed (2·dsed with `stop_time_cond`) plus
    /// global_cond_dim.
    pub fn cond_dim(&self) -> i64 {
        let steps = if self.stop_time_cond { 2 } else { 1 };
        steps * self.diffusion_step_embed_dim + self.global_cond_dim.unwrap_or(0)
    }

    /// The total downsampling factor 2^(len(down_dims) − 1) that the horizon must be divisible by.
    pub fn horizon_factor(&self) -> i64 {
        1i64 << self.down_dims.len().saturating_sub(1)
    }

    /// Checks the configuration's ranges (the layer constructors check group divisibility).
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |m: String| Err(NnError::Config(m));
        if self.input_dim <= 0 {
            return bad(format!("input_dim must be positive, got {}", self.input_dim));
        }
        if self.down_dims.is_empty() || self.down_dims.iter().any(|&d| d <= 0) {
            return bad(format!("down_dims must be a non-empty list of positive widths, got {:?}", self.down_dims));
        }
        if self.down_dims.len() > 30 {
            return bad(format!("down_dims has {} levels; at most 30 are supported", self.down_dims.len()));
        }
        if self.kernel_size <= 0 || self.kernel_size % 2 == 0 {
            return bad(format!("kernel_size must be odd and positive (padding k/2 keeps T), got {}", self.kernel_size));
        }
        if let Some(g) = self.global_cond_dim {
            if g < 0 {
                return bad(format!("global_cond_dim must be >= 0, got {g}"));
            }
        }
        if let Some(l) = self.local_cond_dim {
            if l <= 0 {
                return bad(format!("local_cond_dim must be positive, got {l}"));
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout must be in [0, 1), got {}", self.dropout));
        }
        Ok(())
    }
}

/// A down level: two residual blocks and, except on the last level, a downsampler.
#[derive(Debug)]
struct DownLevel {
    res: [ConditionalResidualBlock1D; 2],
    down: Option<Downsample1d>,
}

/// An up level: two residual blocks and an upsampler.
#[derive(Debug)]
struct UpLevel {
    res: [ConditionalResidualBlock1D; 2],
    up: Upsample1d,
}

/// Diffusion Policy's conditional 1-D U-Net. See the [module docs](self) for the maths.
#[derive(Debug)]
pub struct ConditionalUnet1D {
    cfg: ConditionalUnet1DConfig,
    step_emb: SinusoidalPosEmb,
    step_fc1: Linear,
    step_fc2: Linear,
    local_cond_encoder: Option<[ConditionalResidualBlock1D; 2]>,
    down_modules: Vec<DownLevel>,
    mid_modules: [ConditionalResidualBlock1D; 2],
    up_modules: Vec<UpLevel>,
    final_block: Conv1dBlock,
    final_proj: Conv1d,
    /// Training mode: the residual blocks' dropout is active.
    training: bool,
}

impl ConditionalUnet1D {
    /// Creates the network's parameters under `p` with `diffusion_policy`'s names.
    pub fn new(p: &Path, cfg: &ConditionalUnet1DConfig) -> Result<Self, NnError> {
        cfg.validate()?;
        let dsed = cfg.diffusion_step_embed_dim;
        let (k, g, scale) = (cfg.kernel_size, cfg.n_groups, cfg.cond_predict_scale);
        let cond_dim = cfg.cond_dim();
        let res = |p: &Path, i: i64, o: i64| Ok::<_, NnError>(ConditionalResidualBlock1D::new(p, i, o, cond_dim, k, g, scale)?.with_dropout(cfg.dropout));

        let step_emb = SinusoidalPosEmb::new(dsed, p.device())?;
        let enc = p / "diffusion_step_encoder";
        let step_fc1 = Linear::new(&(&enc / "1"), dsed, 4 * dsed)?;
        let step_fc2 = Linear::new(&(&enc / "3"), 4 * dsed, dsed)?;

        let mut all_dims = vec![cfg.input_dim];
        all_dims.extend_from_slice(&cfg.down_dims);
        let in_out: Vec<(i64, i64)> = all_dims.windows(2).map(|w| (w[0], w[1])).collect();
        let d0 = cfg.down_dims[0];

        let local_cond_encoder = match cfg.local_cond_dim {
            Some(l) => {
                let lp = p / "local_cond_encoder";
                Some([res(&(&lp / "0"), l, d0)?, res(&(&lp / "1"), l, d0)?])
            }
            None => None,
        };

        let dp = p / "down_modules";
        let mut down_modules = Vec::with_capacity(in_out.len());
        for (i, &(din, dout)) in in_out.iter().enumerate() {
            let lp = &dp / i;
            let is_last = i + 1 >= in_out.len();
            down_modules.push(DownLevel {
                res: [res(&(&lp / "0"), din, dout)?, res(&(&lp / "1"), dout, dout)?],
                down: if is_last { None } else { Some(Downsample1d::new(&(&lp / "2"), dout)?) },
            });
        }

        let mid = cfg.down_dims[cfg.down_dims.len() - 1];
        let mp = p / "mid_modules";
        let mid_modules = [res(&(&mp / "0"), mid, mid)?, res(&(&mp / "1"), mid, mid)?];

        let up = p / "up_modules";
        let mut up_modules = Vec::with_capacity(in_out.len().saturating_sub(1));
        for (j, &(din, dout)) in in_out[1..].iter().rev().enumerate() {
            let lp = &up / j;
            up_modules.push(UpLevel {
                res: [res(&(&lp / "0"), 2 * dout, din)?, res(&(&lp / "1"), din, din)?],
                up: Upsample1d::new(&(&lp / "2"), din)?,
            });
        }

        let fp = p / "final_conv";
        // The reference does not pass n_groups to final_conv: it keeps Conv1dBlock's default of 8.
        let final_block = Conv1dBlock::new(&(&fp / "0"), d0, d0, k, 8)?;
        let final_proj = Conv1d::new(&(&fp / "1"), d0, cfg.input_dim, 1, 1, 0)?;

        Ok(Self {
            cfg: cfg.clone(),
            step_emb,
            step_fc1,
            step_fc2,
            local_cond_encoder,
            down_modules,
            mid_modules,
            up_modules,
            final_block,
            final_proj,
            training: false,
        })
    }

    /// The configuration the network was built from.
    pub fn config(&self) -> &ConditionalUnet1DConfig {
        &self.cfg
    }

    /// Training mode switches the residual blocks' dropout on (`cfg.dropout` > 0); off (the
    /// default) every forward is deterministic.
    pub fn set_training(&mut self, on: bool) {
        self.training = on;
    }

    /// Predicts the noise (or the clean sample) for a noisy action sequence.
    ///
    /// # Shapes
    /// - `sample`: (B, T, input_dim), floating, T divisible by 2^(len(down_dims) − 1);
    /// - `timestep`: (B,), (1,) or 0-d, integer or floating (broadcast to B);
    /// - `global_cond`: (B, global_cond_dim), required iff the config has a `global_cond_dim`;
    /// - returns (B, T, input_dim).
    ///
    /// A `stop_time_cond` network refuses: it runs through
    /// [`forward_with_stop_time`](Self::forward_with_stop_time).
    pub fn forward(&self, sample: &Tensor, timestep: &Tensor, global_cond: Option<&Tensor>) -> Result<Tensor, NnError> {
        self.forward_with_local_cond(sample, timestep, None, global_cond)
    }

    /// As [`forward`](Self::forward), with optional per-step local conditioning.
    ///
    /// As in the reference, the first local-cond block's output is added after the first residual
    /// block of the first down level; the second block's output is never used (an upstream bug kept
    /// for checkpoint compatibility), so it is not computed here. Not checked against a reference
    /// fixture yet (none exists with local conditioning).
    ///
    /// # Shapes
    /// As `forward`, plus `local_cond`: (B, T, local_cond_dim).
    pub fn forward_with_local_cond(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        local_cond: Option<&Tensor>,
        global_cond: Option<&Tensor>,
    ) -> Result<Tensor, NnError> {
        if self.cfg.stop_time_cond {
            return Err(NnError::Config("this network conditions on a stop time too (stop_time_cond): call forward_with_stop_time".into()));
        }
        let (b, _) = self.check_sample(sample)?;
        let emb = self.encode_step(timestep, b, sample, "timestep")?;
        self.forward_cond(sample, emb, local_cond, global_cond)
    }

    /// The Consistency Policy student's forward (`stop_time_cond` networks only): as
    /// [`forward`](Self::forward) with cond = [emb(t) ‖ emb(s) ‖ global_cond], both times through
    /// the one shared `diffusion_step_encoder`.
    ///
    /// # Shapes
    /// - `sample`: (B, T, input_dim), floating, T divisible by 2^(len(down_dims) − 1);
    /// - `timestep`, `stop_time`: each (B,), (1,) or 0-d, integer or floating (broadcast to B);
    /// - `global_cond`: (B, global_cond_dim), required iff the config has a `global_cond_dim`;
    /// - returns (B, T, input_dim).
    pub fn forward_with_stop_time(
        &self,
        sample: &Tensor,
        timestep: &Tensor,
        stop_time: &Tensor,
        global_cond: Option<&Tensor>,
    ) -> Result<Tensor, NnError> {
        if !self.cfg.stop_time_cond {
            return Err(NnError::Config("this network has no stop-time conditioning (stop_time_cond is false): call forward".into()));
        }
        let (b, _) = self.check_sample(sample)?;
        let emb_t = self.encode_step(timestep, b, sample, "timestep")?;
        let emb_s = self.encode_step(stop_time, b, sample, "stop_time")?;
        self.forward_cond(sample, Tensor::f_cat(&[emb_t, emb_s], -1)?, None, global_cond)
    }

    /// Checks `sample` against the config and returns (B, T).
    fn check_sample(&self, sample: &Tensor) -> Result<(i64, i64), NnError> {
        let size = check_rank(sample, "sample", 3, "(B, T, input_dim)")?;
        let (b, t, c) = (size[0], size[1], size[2]);
        if c != self.cfg.input_dim {
            return Err(NnError::Shape { name: "sample", expected: format!("(B, T, {})", self.cfg.input_dim), got: size });
        }
        let factor = self.cfg.horizon_factor();
        if t % factor != 0 || t == 0 {
            return Err(NnError::Horizon { horizon: t, factor, levels: self.cfg.down_dims.len() - 1 });
        }
        Ok((b, t))
    }

    /// The step embedding MLP(SinEmb(k)) of a timestep, broadcast to the batch (0-d or (1,) to
    /// (B,), else exactly (B,)), on `like`'s device.
    ///
    /// # Shapes
    /// - `timestep`: (B,), (1,) or 0-d; returns (B, dsed).
    fn encode_step(&self, timestep: &Tensor, b: i64, like: &Tensor, name: &'static str) -> Result<Tensor, NnError> {
        let ts = broadcast_timestep(timestep, b, like.device()).map_err(|e| match e {
            NnError::Shape { expected, got, .. } => NnError::Shape { name, expected, got },
            other => other,
        })?;
        let emb = self.step_emb.forward(&ts)?.f_to_kind(self.step_fc1.weight.kind())?;
        Ok(self.step_fc2.forward(&self.step_fc1.forward(&emb)?.f_mish()?)?)
    }

    /// The U-Net body on a checked `sample` and its step embedding(s) `emb` (B, dsed or
    /// 2·dsed): cond = [step_cond ‖ global_cond], then the FiLM-conditioned levels.
    fn forward_cond(
        &self,
        sample: &Tensor,
        emb: Tensor,
        local_cond: Option<&Tensor>,
        global_cond: Option<&Tensor>,
    ) -> Result<Tensor, NnError> {
        let (b, t) = (sample.size()[0], sample.size()[1]);
        let cond = match (self.cfg.global_cond_dim, global_cond) {
            (Some(gd), Some(gc)) => {
                let gs = gc.size();
                if gs.len() != 2 || gs[0] != b || gs[1] != gd {
                    return Err(NnError::Shape { name: "global_cond", expected: format!("(B, G) = ({b}, {gd})"), got: gs });
                }
                Tensor::f_cat(&[&emb, gc], -1)?
            }
            (None, None) => emb,
            (Some(gd), None) => {
                return Err(NnError::Config(format!("this network was built with global_cond_dim {gd}: pass global_cond (B, {gd})")))
            }
            (None, Some(gc)) => {
                return Err(NnError::Shape { name: "global_cond", expected: "nothing (the network has no global_cond_dim)".into(), got: gc.size() })
            }
        };
        // Every cond_encoder starts with Mish(cond): compute it once for all blocks.
        let cond = cond.f_mish()?;

        // (B, T, C) → (B, C, T), a view.
        let mut x = sample.f_transpose(1, 2)?;

        let h_local = match (&self.local_cond_encoder, local_cond) {
            (Some(enc), Some(lc)) => {
                let ls = lc.size();
                let ld = self.cfg.local_cond_dim.unwrap_or(0);
                if ls.len() != 3 || ls[0] != b || ls[1] != t || ls[2] != ld {
                    return Err(NnError::Shape { name: "local_cond", expected: format!("(B, T, L) = ({b}, {t}, {ld})"), got: ls });
                }
                Some(enc[0].forward_activated_t(&lc.f_transpose(1, 2)?, &cond, self.training)?)
            }
            (None, Some(lc)) => {
                return Err(NnError::Shape { name: "local_cond", expected: "nothing (the network has no local_cond_dim)".into(), got: lc.size() })
            }
            (_, None) => None,
        };

        let mut skips = Vec::with_capacity(self.down_modules.len());
        for (i, level) in self.down_modules.iter().enumerate() {
            x = level.res[0].forward_activated_t(&x, &cond, self.training)?;
            if i == 0 {
                if let Some(hl) = &h_local {
                    x = x.f_add(hl)?;
                }
            }
            x = level.res[1].forward_activated_t(&x, &cond, self.training)?;
            match &level.down {
                Some(d) => {
                    let next = d.forward(&x)?;
                    skips.push(x);
                    x = next;
                }
                None => skips.push(x.shallow_clone()),
            }
        }
        for m in &self.mid_modules {
            x = m.forward_activated_t(&x, &cond, self.training)?;
        }
        for level in &self.up_modules {
            // `skips` has one more entry than there are up levels; the first is never popped.
            let skip = skips.pop().ok_or_else(|| NnError::Config("internal: U-Net skip stack underflow".into()))?;
            x = Tensor::f_cat(&[&x, &skip], 1)?;
            x = level.res[0].forward_activated_t(&x, &cond, self.training)?;
            x = level.res[1].forward_activated_t(&x, &cond, self.training)?;
            x = level.up.forward(&x)?;
        }
        let x = self.final_proj.forward(&self.final_block.forward(&x)?)?;
        // (B, C, T) → (B, T, C), a view (as the reference's einops rearrange).
        Ok(x.f_transpose(1, 2)?)
    }
}

/// The number of scalar parameters in a `VarStore` (trainable or not).
pub fn count_parameters(vs: &tch::nn::VarStore) -> i64 {
    vs.variables().values().map(|t| t.numel() as i64).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn::VarStore, Device, Kind};

    fn tiny(stop_time_cond: bool) -> ConditionalUnet1DConfig {
        ConditionalUnet1DConfig { stop_time_cond, diffusion_step_embed_dim: 8, down_dims: vec![8, 16], cond_predict_scale: true, ..ConditionalUnet1DConfig::new(2, Some(6)) }
    }

    #[test]
    fn stop_time_conditioning_widens_only_the_film_weights_and_has_its_own_forward() {
        let _rng = crate::torch_rng_lock();
        let (tvs, svs) = (VarStore::new(Device::Cpu), VarStore::new(Device::Cpu));
        let teacher = ConditionalUnet1D::new(&tvs.root(), &tiny(false)).unwrap();
        let student = ConditionalUnet1D::new(&svs.root(), &tiny(true)).unwrap();
        assert_eq!((tiny(false).cond_dim(), tiny(true).cond_dim()), (14, 22));
        let (tv, sv) = (tvs.variables(), svs.variables());
        let mut tk: Vec<_> = tv.keys().collect();
        let mut sk: Vec<_> = sv.keys().collect();
        tk.sort();
        sk.sort();
        assert_eq!(tk, sk, "the same key names");
        for (k, t) in &tv {
            let (ts, ss) = (t.size(), sv[k].size());
            if k.ends_with("cond_encoder.1.weight") {
                assert_eq!((ss[0], ss[1]), (ts[0], ts[1] + 8), "{k}");
            } else {
                assert_eq!(ts, ss, "{k}");
            }
        }
        let x = Tensor::randn([3, 4, 2], (Kind::Float, Device::Cpu));
        let (t, s) = (Tensor::from_slice(&[5.0f32, 1.0, -3.0]), Tensor::from(0.5f32));
        let g = Tensor::randn([3, 6], (Kind::Float, Device::Cpu));
        assert_eq!(student.forward_with_stop_time(&x, &t, &s, Some(&g)).unwrap().size(), vec![3, 4, 2]);
        assert!(matches!(student.forward(&x, &t, Some(&g)), Err(NnError::Config(_))), "forward refuses a student");
        assert!(matches!(teacher.forward_with_stop_time(&x, &t, &s, Some(&g)), Err(NnError::Config(_))), "and vice versa");
        let bad_s = Tensor::zeros([2], (Kind::Float, Device::Cpu));
        assert!(matches!(student.forward_with_stop_time(&x, &t, &bad_s, Some(&g)), Err(NnError::Shape { name: "stop_time", .. })));
        assert!(matches!(student.forward_with_stop_time(&x, &t, &s, None), Err(NnError::Config(_))));
        // The flag is written out only when set, so existing configs serialize as before.
        assert!(!serde_json::to_string(&tiny(false)).unwrap().contains("stop_time_cond"));
        let back: ConditionalUnet1DConfig = serde_json::from_str(&serde_json::to_string(&tiny(true)).unwrap()).unwrap();
        assert_eq!(back, tiny(true));
    }

    #[test]
    fn dropout_is_active_only_in_training_mode_and_leaves_the_keys_alone() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(0);
        let plain = tiny(false);
        let with = ConditionalUnet1DConfig { dropout: 0.2, ..plain.clone() };
        let (pvs, dvs) = (VarStore::new(Device::Cpu), VarStore::new(Device::Cpu));
        let _a = ConditionalUnet1D::new(&pvs.root(), &plain).unwrap();
        let mut net = ConditionalUnet1D::new(&dvs.root(), &with).unwrap();
        let mut pk: Vec<_> = pvs.variables().into_keys().collect();
        let mut dk: Vec<_> = dvs.variables().into_keys().collect();
        pk.sort();
        dk.sort();
        assert_eq!(pk, dk, "dropout adds no parameters");
        let x = Tensor::randn([3, 4, 2], (Kind::Float, Device::Cpu));
        let t = Tensor::from_slice(&[5i64, 1, 30]);
        let g = Tensor::randn([3, 6], (Kind::Float, Device::Cpu));
        let run = |n: &ConditionalUnet1D| n.forward(&x, &t, Some(&g)).unwrap();
        let (e1, e2) = (run(&net), run(&net));
        assert_eq!(f64::try_from((&e1 - &e2).abs().max()).unwrap(), 0.0, "eval mode is deterministic");
        net.set_training(true);
        let (t1, t2) = (run(&net), run(&net));
        assert!(f64::try_from((&t1 - &t2).abs().max()).unwrap() > 1e-4, "training mode drops units");
        net.set_training(false);
        assert_eq!(f64::try_from((&run(&net) - &e1).abs().max()).unwrap(), 0.0);
        // Written out only when set; out-of-range rates are refused.
        assert!(!serde_json::to_string(&plain).unwrap().contains("dropout"));
        assert!(serde_json::to_string(&with).unwrap().contains("\"dropout\":0.2"));
        assert!(ConditionalUnet1DConfig { dropout: 1.0, ..plain.clone() }.validate().is_err());
        assert!(ConditionalUnet1DConfig { dropout: -0.1, ..plain }.validate().is_err());
    }
}
