//! A policy's configuration (`[policy]` of a run config): the kind, the windows, and each kind's
//! own table, whose types live beside the kinds (`[policy.unet]` in `nn`, `[policy.lstm_gmm]` in
//! `lstm_gmm.rs`, …). The run config (`diffpolicy::config::RunConfig`) composes this with the task,
//! training and evaluation tables; nothing here knows about those.
use serde::{Deserialize, Serialize};

use crate::diffusion::SchedulerConfig;
use crate::nn::{ConditionalUnet1DConfig, TransformerForDiffusionConfig};
use super::consistency::ConsistencyConfig;
use super::edm::{ChunkWindows, EdmConfig};
use super::ibc::IbcConfig;
use super::image_obs::ImageObsConfig;
use super::lstm_gmm::LstmGmmConfig;
use super::point_cloud_obs::PointCloudObsConfig;

/// A value of `[policy]` that cannot work, with its dotted key (`policy.horizon`, …).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid config value for `{key}`: {message}")]
pub struct PolicyConfigError {
    pub key: String,
    pub message: String,
}

/// The kind of policy head trained on the windows.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// Denoising diffusion over the action chunk (Chi et al. 2023).
    Diffusion,
    /// Behaviour cloning by mean-squared-error regression of the action chunk.
    BcMse,
    /// robomimic's BC-RNN with a Gaussian-mixture head (`[policy.lstm_gmm]`).
    LstmGmm,
    /// Implicit BC: an energy MLP with derivative-free optimisation (`[policy.ibc]`).
    Ibc,
    /// The EDM (Karras) teacher of Consistency Policy on the U-Net (`[policy.edm]`).
    Edm,
    /// Consistency Policy: a student distilled from an EDM teacher (`[policy.consistency]`).
    Consistency,
}

impl PolicyKind {
    /// The method's name, for tables, reports and progress bars.
    pub fn method_name(self) -> &'static str {
        match self {
            PolicyKind::Diffusion => "diffusion (DDPM, U-Net)",
            PolicyKind::BcMse => "BC-MSE (same U-Net)",
            PolicyKind::LstmGmm => "LSTM-GMM (BC-RNN)",
            PolicyKind::Ibc => "IBC (energy MLP, DFO)",
            PolicyKind::Edm => "EDM teacher (Heun, U-Net)",
            PolicyKind::Consistency => "Consistency Policy (U-Net)",
        }
    }

    /// Whether the kind is [`super::DiffusionPolicy`]: a noise network chosen by `policy.network`
    /// (the U-Net or the transformer), denoising (`diffusion`) or regressing (`bc_mse`) the chunk.
    /// The EDM teacher and the consistency student run the U-Net too, as kinds of their own.
    pub fn is_noise_net_kind(self) -> bool {
        matches!(self, PolicyKind::Diffusion | PolicyKind::BcMse)
    }

    /// The name used in configs, run folders and reports.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Diffusion => "diffusion",
            PolicyKind::BcMse => "bc_mse",
            PolicyKind::LstmGmm => "lstm_gmm",
            PolicyKind::Ibc => "ibc",
            PolicyKind::Edm => "edm",
            PolicyKind::Consistency => "consistency",
        }
    }
}

/// The noise network of a `diffusion` (or `bc_mse`) policy.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum NoiseNetKind {
    /// The CNN `ConditionalUnet1D` with FiLM (`[policy.unet]`): "DP-C".
    #[default]
    Unet,
    /// The `TransformerForDiffusion` (`[policy.transformer]`): "DP-T".
    Transformer,
}

/// Policy windows and networks.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub kind: PolicyKind,
    /// Prediction horizon T (actions per sampled chunk).
    pub horizon: usize,
    /// Observation history T_o.
    pub n_obs_steps: usize,
    /// Actions executed per chunk T_e (receding horizon).
    pub n_action_steps: usize,
    /// The noise network of `diffusion` and `bc_mse`: `unet` (default) or `transformer`.
    #[serde(default, skip_serializing_if = "is_default")]
    pub network: NoiseNetKind,
    /// The U-Net of `network = "unet"`. `input_dim` and `global_cond_dim` are filled in from the data.
    #[serde(default)]
    pub unet: ConditionalUnet1DConfig,
    /// The transformer of `network = "transformer"`. `input_dim`, `output_dim`, `horizon`,
    /// `n_obs_steps` and `cond_dim` are filled in from the data and the windows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transformer: Option<TransformerForDiffusionConfig>,
    #[serde(default)]
    pub scheduler: SchedulerConfig,
    /// The network of `lstm_gmm` (its windows are this table's `horizon`/`n_obs_steps`/`n_action_steps`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lstm_gmm: Option<LstmGmmConfig>,
    /// The energy model and optimiser of `ibc`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ibc: Option<IbcConfig>,
    /// The EDM parameterization of `edm`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub edm: Option<EdmConfig>,
    /// The teacher checkpoint, distillation and sampling of `consistency`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub consistency: Option<ConsistencyConfig>,
    /// Cameras and their encoder, for image-conditioned `diffusion` and `bc_mse` on the U-Net
    /// (absent: low-dimensional observations only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<ImageObsConfig>,
    /// DP3's point cloud and encoder, for point-cloud-conditioned `diffusion` and `bc_mse` on the
    /// U-Net (the observation vector is then `[state ‖ N·C point values]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub point_cloud: Option<PointCloudObsConfig>,
    /// `diffusion`: train the denoiser to continue a committed prefix, for the `rtc-trained`
    /// execution (absent: trained as diffusion_policy trains it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prefix_conditioning: Option<PrefixConditioning>,
}

/// `[policy.prefix_conditioning]`: training-time action conditioning for real-time chunking
/// (the follow-up to RTC by Black, Galliker and Levine: "Training-Time Action Conditioning for
/// Efficient Real-Time Chunking", 2025). With probability `probability` a training window gets a
/// delay d drawn uniformly from 1..=`max_delay`; its d actions from index T_o − 1 (the actions a
/// robot executes while the next chunk is computed) enter the denoiser clean instead of noised
/// and are left out of the loss, so the network learns to continue them. The other windows train
/// as usual, so `sync` and `async` execution are unchanged in kind.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PrefixConditioning {
    /// The longest delay trained (and so the longest `rtc-trained` accepts), in control steps.
    pub max_delay: usize,
    /// The fraction of windows trained with a prefix.
    #[serde(default = "half")]
    pub probability: f64,
}

fn half() -> f64 {
    0.5
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}

impl PolicyConfig {
    /// The method's name: [`PolicyKind::method_name`], with the transformer noise network named
    /// (DP-T) where `policy.network` selects it.
    pub fn method_name(&self) -> &'static str {
        match (self.kind, self.network) {
            (PolicyKind::Diffusion, NoiseNetKind::Transformer) => "DP-T (DDPM, transformer)",
            (PolicyKind::BcMse, NoiseNetKind::Transformer) => "BC-MSE (transformer)",
            (kind, _) => kind.method_name(),
        }
    }

    /// The `lstm_gmm` network config, with this table's windows.
    pub fn lstm_gmm_config(&self) -> LstmGmmConfig {
        let mut c = self.lstm_gmm.clone().unwrap_or_default();
        (c.horizon, c.n_obs_steps, c.n_action_steps) = (self.horizon, self.n_obs_steps, self.n_action_steps);
        c
    }

    fn windows(&self) -> ChunkWindows {
        ChunkWindows { horizon: self.horizon, n_obs_steps: self.n_obs_steps, n_action_steps: self.n_action_steps }
    }

    /// The `edm` teacher config, with this table's windows and U-Net.
    pub fn edm_config(&self) -> EdmConfig {
        let mut c = self.edm.clone().unwrap_or_default();
        (c.windows, c.unet) = (self.windows(), self.unet.clone());
        c
    }

    /// The `consistency` student config, with this table's windows and U-Net.
    pub fn consistency_config(&self) -> ConsistencyConfig {
        let mut c = self.consistency.clone().unwrap_or_default();
        (c.windows, c.unet) = (self.windows(), self.unet.clone());
        c
    }

    /// The longest committed prefix the policy was trained to continue
    /// (`prefix_conditioning.max_delay`, for the `rtc-trained` execution); 0 without it.
    pub fn prefix_trained_delay(&self) -> usize {
        self.prefix_conditioning.as_ref().map_or(0, |pc| pc.max_delay)
    }

    /// The `ibc` model config, with this table's windows.
    pub fn ibc_config(&self) -> IbcConfig {
        let mut c = self.ibc.clone().unwrap_or_default();
        (c.horizon, c.n_obs_steps, c.n_action_steps) = (self.horizon, self.n_obs_steps, self.n_action_steps);
        c
    }
}


impl PolicyConfig {
    /// Checks the windows and the kind's own table.
    pub fn validate(&self) -> Result<(), PolicyConfigError> {
        let p = self;
        let invalid = |key: &str, message: String| Err(PolicyConfigError { key: key.into(), message });
        if p.n_obs_steps == 0 {
            return invalid("policy.n_obs_steps", "must be at least 1".into());
        }
        if p.n_action_steps == 0 || p.n_obs_steps - 1 + p.n_action_steps > p.horizon {
            return invalid(
                "policy.n_action_steps",
                format!(
                    "need 1 <= n_action_steps and n_obs_steps - 1 + n_action_steps <= horizon ({} - 1 + {} > {})",
                    p.n_obs_steps, p.n_action_steps, p.horizon
                ),
            );
        }
        if let Some(pc) = &p.prefix_conditioning {
            if p.kind != PolicyKind::Diffusion {
                return invalid("policy.prefix_conditioning", format!("trains a diffusion policy's denoiser; a {} policy has none", p.kind.name()));
            }
            if pc.max_delay == 0 || p.n_obs_steps - 1 + pc.max_delay + p.n_action_steps > p.horizon {
                return invalid(
                    "policy.prefix_conditioning.max_delay",
                    format!("must be between 1 and horizon - (n_obs_steps - 1) - n_action_steps = {}", p.horizon.saturating_sub(p.n_obs_steps - 1 + p.n_action_steps)),
                );
            }
            if !(0.0..=1.0).contains(&pc.probability) {
                return invalid("policy.prefix_conditioning.probability", format!("{} is not a probability", pc.probability));
            }
        }
        match p.kind {
            PolicyKind::Diffusion | PolicyKind::BcMse if p.network == NoiseNetKind::Transformer => {
                let t = crate::policy::diffusion::transformer_config_for(p, 1, 1);
                if let Err(e) = t.validate() {
                    return invalid("policy.transformer", e.to_string());
                }
            }
            PolicyKind::Diffusion | PolicyKind::BcMse => {
                let levels = p.unet.down_dims.len();
                if levels == 0 {
                    return invalid("policy.unet.down_dims", "must list at least one width".into());
                }
                let div = 1usize << (levels - 1);
                if p.horizon % div != 0 {
                    return invalid("policy.horizon", format!("must be divisible by 2^(len(down_dims)-1) = {div}"));
                }
            }
            PolicyKind::LstmGmm => {
                if p.n_obs_steps != 1 || p.n_action_steps != 1 {
                    return invalid(
                        "policy.n_obs_steps",
                        format!(
                            "lstm_gmm carries its history in the LSTM state: n_obs_steps and n_action_steps must be 1 (got {} and {})",
                            p.n_obs_steps, p.n_action_steps
                        ),
                    );
                }
                if let Err(e) = p.lstm_gmm_config().validate() {
                    return invalid("policy.lstm_gmm", format!("{e:#}"));
                }
            }
            PolicyKind::Ibc => {
                if let Err(e) = p.ibc_config().validate() {
                    return invalid("policy.ibc", format!("{e:#}"));
                }
            }
            PolicyKind::Edm => {
                if let Err(e) = p.edm_config().validate() {
                    return invalid("policy.edm", format!("{e:#}"));
                }
            }
            PolicyKind::Consistency => {
                let c = p.consistency_config();
                if let Err(e) = c.validate() {
                    return invalid("policy.consistency", format!("{e:#}"));
                }
                if c.teacher_checkpoint.is_empty() {
                    return invalid("policy.consistency.teacher_checkpoint", "the student needs the EDM teacher's checkpoint".into());
                }
            }
        }
        Ok(())
    }
}
