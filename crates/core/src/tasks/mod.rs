//! Tasks: where a run's demonstrations come from, and how the data is laid out for training.
pub mod obstacle;
