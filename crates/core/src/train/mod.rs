//! Training: saving and resuming runs, data-parallel ranks, metrics and plots, and the loop itself.
pub mod data_parallel;
pub mod metrics;
pub mod plot;
pub mod run_lock;
pub mod saved;
pub mod trainer;

pub use trainer::{train, TrainOptions, TrainOutcome};
