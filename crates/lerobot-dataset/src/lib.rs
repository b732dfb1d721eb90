//! LeRobot datasets, read as `lerobot.datasets.lerobot_dataset.LeRobotDataset` reads them.
//!
//! v3.0 layout, as lerobot 0.4.4 writes it (docs/INTEROP.md, "LeRobot datasets"):
//! ```text
//! meta/info.json                         version, fps, features (dtype, shape, names), path templates
//! meta/stats.json                        global stats
//! meta/tasks.parquet
//! meta/episodes/chunk-*/file-*.parquet   per episode: length, [dataset_from_index, dataset_to_index),
//!                                        data/{chunk,file}_index, videos/{key}/{chunk,file}_index, {from,to}_timestamp
//! data/chunk-*/file-*.parquet            many episodes per file: features + timestamp, frame_index,
//!                                        episode_index, index, task_index
//! videos/{key}/chunk-*/file-*.mp4        episodes concatenated
//! ```
//! [`LeRobotDataset::window`] gives `delta_timestamps` windows with LeRobot's edge padding and
//! `{key}_is_pad` flags ([`window`]); video features are decoded from AV1 ([`video`]).
//!
//! No tensor engine here: values are plain vectors.
pub mod dataset;
pub mod error;
pub mod info;
pub mod items;
pub mod loader;
pub mod table;
pub mod video;
pub mod window;
pub mod write;
pub mod convert;

pub use dataset::{Episode, LeRobotDataset, VideoSpan, WindowValue, DEFAULT_FRAME_CACHE};
pub use error::{DatasetError, Result};
pub use info::{FeatureInfo, Features, Info};
pub use items::{items, write_items, ItemsRequest};
pub use loader::{throughput, Batch, Loader, LoaderConfig};
pub use table::{Column, Values};
pub use window::{parse_offsets, Window, DEFAULT_TOLERANCE_S};
pub use write::{DatasetWriter, EpisodeData, FeatureSpec, WriteOptions};
