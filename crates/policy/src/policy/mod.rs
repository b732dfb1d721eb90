//! Policies and their execution: the diffusion policy on the U-Net or the transformer (and
//! BC-MSE on the same networks), with camera (`image_obs`) or DP3 point-cloud (`point_cloud_obs`)
//! observations; the LSTM-GMM and IBC baselines; the EDM teacher and the Consistency Policy
//! student; [`Policy`] over all six kinds; named inference settings (`sampling`); and the
//! receding-horizon runner that turns predictions into a stream of actions.
pub mod checkpoint;
pub mod config;
pub mod consistency;
pub mod diffusion;
pub mod dispatch;
pub mod edm;
pub mod engine;
pub mod ibc;
pub mod image_obs;
pub mod lstm_gmm;
pub mod model;
pub mod point_cloud_obs;
pub mod registry;
pub mod runner;
pub mod sampling;

pub use config::{NoiseNetKind, PolicyConfig, PolicyKind};
pub use diffusion::{ActionChunk, DiffusionPolicy};
pub use dispatch::Policy;
pub use engine::{EngineInfo, Runtime, RuntimeSelection};
pub use model::PolicyModel;
pub use runner::{kept_for_continuation, Execution, ExecutionReport, RecedingHorizon, Smoothness, Strategy};
pub use sampling::Sampling;
