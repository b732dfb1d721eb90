//! diffpolicy-policy: the policies of diffpolicy, on the networks of [`diffpolicy_nn`].
//!
//! - [`data`]: episodes, the [-1, 1] normalizer, the sequence sampler that cuts demonstrations
//!   into windows, and image augmentation;
//! - [`policy`]: the six policy kinds (diffusion, BC-MSE, LSTM-GMM, IBC, EDM, consistency) behind
//!   one [`policy::Policy`], each kind's config beside it, named inference settings,
//!   receding-horizon execution, and the checkpoint file (reading a policy back).
//!
//! The layer below is re-exported under its own names (`diffpolicy_policy::nn`, …), so the code
//! here names it as `crate::nn` like its own modules.
pub mod data;
pub mod policy;

pub use diffpolicy_nn::{atomic, consistency, diffusion, fixtures, nn, progress, tch, torch_rng_lock};
