//! `diffpolicy dataset convert` from a robomimic hdf5 file to diffusion_policy's zarr
//! replay-buffer layout, so that every trainer that reads replay buffers reads robomimic data.
//!
//! Per demo, in robomimic's demo order (or only the demos of one `mask/<filter>`):
//! - every `obs/<key>` becomes `data/<key>` (robomimic's names: `object-state` is written as
//!   `object`), with its dtype (images stay uint8 HWC);
//! - `actions` (the delta actions) becomes `data/action`, and `actions_abs` (the controller's
//!   absolute goals: position, axis-angle, gripper per arm), when present, `data/action_abs`;
//! - `states` (the flattened MuJoCo state, for replay) becomes `data/states`;
//! - `meta/episode_ends` closes each demo.
//!
//! `next_obs`, `rewards` and `dones` are not written: the next observation is the following
//! row, and success is what the closed-loop evaluation measures.
use std::path::{Path, PathBuf};

use diffpolicy_replay_buffer::{Column, Field, ReplayBufferWriter, WriterOptions};

use crate::array::{Array, ArrayData};
use crate::error::{Result, RobomimicError};
use crate::hdf5::{DemoRead, RobomimicFile};

/// What [`hdf5_to_zarr`] wrote.
#[derive(Clone, Debug)]
pub struct Converted {
    pub output: PathBuf,
    pub episodes: usize,
    pub steps: u64,
    /// The `data/<key>` arrays written.
    pub keys: Vec<String>,
}

fn column(a: &Array) -> Column<'_> {
    match a.data() {
        ArrayData::F32(v) => Column::F32(v),
        ArrayData::F64(v) => Column::F64(v),
        ArrayData::U8(v) => Column::U8(v),
        ArrayData::I64(v) => Column::I64(v),
    }
}

/// Converts `input` to a replay buffer at `output` (`overwrite` replaces one); `filter` keeps the
/// demos of `mask/<filter>` only. `progress(done, total)` is called after each demo.
pub fn hdf5_to_zarr(input: &Path, output: &Path, filter: Option<&str>, overwrite: bool, progress: &mut dyn FnMut(usize, usize)) -> Result<Converted> {
    let file = RobomimicFile::open(input)?;
    let demos: Vec<String> = match filter {
        None => file.demos().to_vec(),
        Some(f) => file
            .mask(f)
            .ok_or_else(|| RobomimicError::BadValue { file: input.to_path_buf(), group: "mask".into(), key: f.into(), reason: format!("no such filter; the file has {:?}", file.masks().keys().collect::<Vec<_>>()) })?
            .to_vec(),
    };
    if demos.is_empty() {
        return Err(RobomimicError::BadValue { file: input.to_path_buf(), group: "data".into(), key: filter.map_or("*".into(), |f| format!("(mask/{f})")), reason: "no demos to convert".into() });
    }
    let steps: usize = demos.iter().map(|d| file.num_samples(d)).sum::<Result<usize>>()?;
    let mut writer = ReplayBufferWriter::create(output, WriterOptions { overwrite, chunk_len_hint: Some(steps as u64), ..Default::default() }).map_err(|e| zarr_error(output, e))?;
    let mut keys = Vec::new();
    let read = DemoRead { obs_keys: None, next_obs: false, states: true };
    for (i, name) in demos.iter().enumerate() {
        let demo = file.read_demo_with(name, &read)?;
        let mut owned: Vec<(String, Vec<u64>, &Array)> = demo.obs.iter().map(|(k, a)| (k.clone(), row_shape(a), a)).collect();
        owned.push(("action".into(), row_shape(&demo.actions), &demo.actions));
        if let Some(a) = &demo.actions_abs {
            owned.push(("action_abs".into(), row_shape(a), a));
        }
        if let Some(a) = &demo.states {
            owned.push(("states".into(), row_shape(a), a));
        }
        if i == 0 {
            keys = owned.iter().map(|(k, _, _)| k.clone()).collect();
        } else if owned.iter().map(|(k, _, _)| k.as_str()).ne(keys.iter().map(String::as_str)) {
            return Err(RobomimicError::BadValue {
                file: input.to_path_buf(),
                group: "data".into(),
                key: name.clone(),
                reason: format!("holds {:?}, but {} holds {keys:?}", owned.iter().map(|(k, _, _)| k).collect::<Vec<_>>(), demos[0]),
            });
        }
        let fields: Vec<Field<'_>> = owned.iter().map(|(k, shape, a)| Field::new(k, shape, column(a))).collect();
        writer.append_episode(&fields).map_err(|e| zarr_error(output, e))?;
        progress(i + 1, demos.len());
    }
    let output = writer.finish().map_err(|e| zarr_error(output, e))?;
    Ok(Converted { output, episodes: demos.len(), steps: steps as u64, keys })
}

fn row_shape(a: &Array) -> Vec<u64> {
    a.shape().iter().skip(1).map(|&d| d as u64).collect()
}

fn zarr_error(output: &Path, e: diffpolicy_replay_buffer::ReplayBufferError) -> RobomimicError {
    RobomimicError::Output { path: output.to_path_buf(), msg: e.to_string() }
}
