//! Training: the LR schedule, EMA weights, saving and resuming runs, and the loop itself.
pub mod metrics;
pub mod plot;
pub mod saved;
pub mod trainer;

pub use trainer::{train, TrainOptions, TrainOutcome};
