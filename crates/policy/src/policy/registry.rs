//! The registry of policy kinds: which type `policy.kind` builds, from which of its tables.
//!
//! Adding a kind: a file implementing [`super::PolicyModel`] (with its config type beside it), a
//! variant of [`PolicyKind`] and its table in `config.rs`, an arm in [`build`] (the compiler
//! points at this match and at the per-kind `validate` arm), and a preset in `configs/`.
use tch::Device;

use super::config::{PolicyConfig, PolicyKind};
use super::consistency::ConsistencyPolicy;
use super::diffusion::{self, DiffusionPolicy};
use super::edm::EdmPolicy;
use super::ibc::IbcPolicy;
use super::lstm_gmm::LstmGmmPolicy;
use super::model::PolicyModel;
use crate::data::normalizer::LinearNormalizer;

/// `cfg` with what the data decides filled in (the noise network's input and condition widths
/// for `obs_dim`/`action_dim` data): the config the policy is built from and stored with.
pub fn resolve(cfg: &PolicyConfig, obs_dim: usize, action_dim: usize) -> PolicyConfig {
    match cfg.kind {
        PolicyKind::Diffusion | PolicyKind::BcMse => diffusion::resolve_config(cfg, obs_dim, action_dim),
        PolicyKind::LstmGmm | PolicyKind::Ibc | PolicyKind::Edm | PolicyKind::Consistency => cfg.clone(),
    }
}

/// Builds `cfg.kind`'s network for `obs_dim`/`action_dim` data with fresh weights; `cfg` is
/// resolved ([`resolve`]). A consistency student's teacher is attached later
/// ([`super::Policy::attach_teacher`]); inference needs none.
pub fn build(
    cfg: &PolicyConfig,
    obs_dim: usize,
    action_dim: usize,
    normalizer: LinearNormalizer,
    device: Device,
) -> anyhow::Result<Box<dyn PolicyModel>> {
    Ok(match cfg.kind {
        PolicyKind::Diffusion | PolicyKind::BcMse => Box::new(DiffusionPolicy::new(cfg, obs_dim, action_dim, normalizer, device)?),
        PolicyKind::LstmGmm => Box::new(LstmGmmPolicy::new(&cfg.lstm_gmm_config(), obs_dim, action_dim, normalizer, device)?),
        PolicyKind::Ibc => Box::new(IbcPolicy::new(&cfg.ibc_config(), obs_dim, action_dim, normalizer, device)?),
        PolicyKind::Edm => Box::new(EdmPolicy::new(&cfg.edm_config(), obs_dim, action_dim, normalizer, device)?),
        PolicyKind::Consistency => Box::new(ConsistencyPolicy::new(&cfg.consistency_config(), obs_dim, action_dim, normalizer, device)?),
    })
}
