//! Training: AdamW, the LR schedule, EMA weights, checkpoints and the loop itself.
pub mod checkpoint;
pub mod ema;
pub mod lr_schedule;
pub mod metrics;
pub mod optim;
pub mod plot;
pub mod saved;
pub mod trainer;

pub use trainer::{train, TrainOptions, TrainOutcome};
