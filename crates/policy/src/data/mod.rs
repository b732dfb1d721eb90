//! Data: demonstrations in memory, diffusion_policy's LinearNormalizer and SequenceSampler.
pub mod augment;
pub mod dataset;
pub mod normalizer;
pub mod sampler;

pub use dataset::{Batch, CameraFrames, DatasetError, EpisodeData, FrameSource, FrameStore, WindowDataset};
