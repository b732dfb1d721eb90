//! Policies and their execution: the U-Net diffusion policy (and BC-MSE on the same network),
//! and the receding-horizon runner that turns action chunks into a stream of actions.
pub mod diffusion;
pub mod ibc;
pub mod lstm_gmm;
pub mod runner;

pub use diffusion::{ActionChunk, UnetPolicy};
pub use runner::RecedingHorizon;
