//! [`PolicyModel`]: what every policy kind implements, so that training, checkpoints,
//! evaluation and serving are written once against [`super::Policy`].
//!
//! A kind is a type in its own file (`diffusion.rs`, `lstm_gmm.rs`, …) that implements this
//! trait, and one arm in [`super::registry`], which builds it from `policy.kind`. The required
//! methods are the ones every kind has (weights, normalizer, a loss, a prediction); the hooks
//! have defaults for kinds without images, optimizer groups, pretrained parts, per-step updates
//! or a recurrent state, so a new kind writes only what it has. Kind-specific controls (a
//! diffusion policy's scheduler, the consistency student's teacher) are reached by downcasting
//! ([`super::Policy::downcast_ref`]).
use std::any::Any;
use std::collections::BTreeMap;

use tch::nn::VarStore;
use tch::Tensor;

use super::diffusion::ActionChunk;
use super::image_obs::ImageObsConfig;
use super::lstm_gmm::RnnState;
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::NoiseSource;

/// The network of one policy kind. `Any` lets [`super::Policy`] reach a kind's own controls;
/// `Send` lets a server move a policy to its inference thread.
pub trait PolicyModel: Any + Send {
    /// The weights, named as the reference implementation's state dict.
    fn vs(&self) -> &VarStore;
    fn vs_mut(&mut self) -> &mut VarStore;
    /// The normalizer of the fields `obs` and `action`.
    fn normalizer(&self) -> &LinearNormalizer;

    /// Training loss for a batch of raw windows.
    ///
    /// # Shapes
    /// - `obs`: (B, T, Do), raw; `action`: (B, T, Da), raw (T = `horizon`)
    /// - `images`: (B, T, N, C, H, W) in [0, 1]; only given to a kind whose
    ///   [`reads_images`](Self::reads_images) is true
    /// - returns a scalar
    fn compute_loss(&self, obs: &Tensor, images: Option<&Tensor>, action: &Tensor) -> anyhow::Result<Tensor>;

    /// A stateless prediction from a raw observation window.
    ///
    /// # Shapes
    /// - `obs`: (B, T_o, Do), raw; `images`: (B, T_o, N, C, H, W) in [0, 1], as for
    ///   [`compute_loss`](Self::compute_loss)
    /// - returns the executable actions (B, T_e, Da) and the whole prediction, raw
    fn predict_action(
        &self,
        obs: &Tensor,
        images: Option<&Tensor>,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<ActionChunk>;

    /// Whether the kind accepts camera images at all (it may still be configured without any);
    /// [`super::Policy`] refuses images for a kind that does not.
    fn reads_images(&self) -> bool {
        false
    }

    /// The cameras and encoder of a visuomotor policy (`None`: no images).
    fn image_config(&self) -> Option<&ImageObsConfig> {
        None
    }

    /// Training mode switches dropout on; nothing for a kind without dropout.
    fn set_training(&mut self, _on: bool) {}

    /// Which parameters get weight decay, by variable name, when the network has optimizer
    /// groups; `None`: every parameter.
    fn weight_decay_groups(&self) -> anyhow::Result<Option<BTreeMap<String, bool>>> {
        Ok(None)
    }

    /// Loads a fresh run's pretrained parts (an image backbone); nothing by default.
    fn load_pretrained(&self) -> anyhow::Result<()> {
        Ok(())
    }

    /// What the trainer does after every optimizer step; nothing by default.
    fn after_step(&mut self) -> anyhow::Result<()> {
        Ok(())
    }

    /// Whether the policy carries a recurrent state across environment steps
    /// ([`step_recurrent`](Self::step_recurrent) instead of
    /// [`predict_action`](Self::predict_action) in closed loop).
    fn is_recurrent(&self) -> bool {
        false
    }

    /// One closed-loop step of a recurrent policy; `state` starts as `None`.
    ///
    /// # Shapes
    /// - `obs_t`: (B, Do), raw; returns (B, Da), raw
    fn step_recurrent(&self, _obs_t: &Tensor, _state: &mut Option<RnnState>, _noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
        anyhow::bail!("this policy is not recurrent")
    }
}

/// The three accessors of a kind that keeps its weights in a `vs: VarStore` field and its
/// normalizer in a `normalizer: LinearNormalizer` field (all six do): `impl PolicyModel for X {
/// weights_in_fields!(); … }`.
macro_rules! weights_in_fields {
    () => {
        fn vs(&self) -> &tch::nn::VarStore {
            &self.vs
        }
        fn vs_mut(&mut self) -> &mut tch::nn::VarStore {
            &mut self.vs
        }
        fn normalizer(&self) -> &crate::data::normalizer::LinearNormalizer {
            &self.normalizer
        }
    };
}
pub(crate) use weights_in_fields;

/// The loss and the prediction of a kind that reads no images, through its own
/// `compute_loss(obs, action)` and `predict_action(obs, steps, noise)`: `impl PolicyModel for X {
/// without_images!(X); … }` ([`super::Policy`] refuses images for such a kind before the call).
macro_rules! without_images {
    ($ty:ty) => {
        fn compute_loss(&self, obs: &tch::Tensor, _images: Option<&tch::Tensor>, action: &tch::Tensor) -> anyhow::Result<tch::Tensor> {
            <$ty>::compute_loss(self, obs, action)
        }
        fn predict_action(
            &self,
            obs: &tch::Tensor,
            _images: Option<&tch::Tensor>,
            steps: usize,
            noise: &mut dyn crate::diffusion::NoiseSource,
        ) -> anyhow::Result<super::diffusion::ActionChunk> {
            <$ty>::predict_action(self, obs, steps, noise)
        }
    };
}
pub(crate) use without_images;

/// What every kind's constructor checks of the data: at least one observation and one action
/// feature, and a normalizer fitted to those widths.
pub fn check_data_dims(obs_dim: usize, action_dim: usize, normalizer: &LinearNormalizer) -> anyhow::Result<()> {
    anyhow::ensure!(obs_dim >= 1 && action_dim >= 1, "obs_dim and action_dim must be >= 1");
    normalizer.check_dims(&[("obs", obs_dim), ("action", action_dim)])?;
    Ok(())
}
