//! Whole jobs that the CLI runs: train-then-evaluate, and the quickstart comparison.
pub mod pusht;
pub mod quickstart;
