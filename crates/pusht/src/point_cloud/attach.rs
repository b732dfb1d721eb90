//! Point clouds attached to a diffusion_policy zarr replay buffer, in DP3's dataset layout:
//! `data/point_cloud` of shape `(N, num_points, channels)` float32 beside the existing arrays.
//!
//! The output is a new store: every `data/*` array of the input is copied episode by episode
//! with its dtype, row shape and chunk shape (DP's Blosc zstd compressor), `meta/episode_ends`
//! is reproduced, and `data/point_cloud` row `i` is
//! `point_cloud(data/state[i, :5] as f64, cfg, seed + i)`.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use diffpolicy_replay_buffer::{
    ArrayInfo, Column, ColumnData, Dtype, Field, ReplayBuffer, ReplayBufferWriter, WriterOptions,
};
use serde::Serialize;

use super::{cropped_points, farthest_point_sample, PointCloudConfig};
use crate::error::PushTError;

/// The key added to the buffer (under `data/`).
pub const POINT_CLOUD_KEY: &str = "point_cloud";

/// What [`attach_point_clouds`] wrote.
#[derive(Clone, Debug, Serialize)]
pub struct AttachSummary {
    pub input: PathBuf,
    pub output: PathBuf,
    pub n_episodes: usize,
    pub n_steps: usize,
    pub num_points: usize,
    pub channels: usize,
    /// The input's `data/*` keys, copied unchanged.
    pub copied_keys: Vec<String>,
    /// Points that survived the workspace crop, before sampling: fewest, mean and most over
    /// the frames.
    pub cropped_min: usize,
    pub cropped_mean: f64,
    pub cropped_max: usize,
    pub wall_s: f64,
}

/// Rows of `row_len` values of a state column, the first five widened to f64.
fn states(col: &ColumnData, row_len: usize) -> Vec<[f64; 5]> {
    match col {
        ColumnData::F32(v) => v.chunks_exact(row_len).map(|r| std::array::from_fn(|k| r[k] as f64)).collect(),
        ColumnData::F64(v) => v.chunks_exact(row_len).map(|r| std::array::from_fn(|k| r[k])).collect(),
        _ => Vec::new(),
    }
}

/// Copies every array of the replay buffer at `input` into a new one at `output`, adding
/// `data/point_cloud` rendered from `data/state[:, :5]`; frame `i` uses seed `seed + i`
/// (wrapping). Calls `progress(done_frames, total)` after each episode. Errors name the file
/// and key. Refuses to overwrite an existing output; a partly written output is removed when a
/// later step fails.
pub fn attach_point_clouds(
    input: &Path,
    output: &Path,
    cfg: &PointCloudConfig,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> Result<AttachSummary, PushTError> {
    let t0 = Instant::now();
    cfg.validate()?;
    if std::fs::symlink_metadata(output).is_ok() {
        return Err(PushTError::OutputExists { path: output.to_path_buf() });
    }
    let rb = ReplayBuffer::open(input)?;
    if rb.n_episodes() == 0 || rb.n_steps() == 0 {
        return Err(PushTError::EmptyReplayBuffer { path: input.to_path_buf() });
    }
    let pc_key = format!("data/{POINT_CLOUD_KEY}");
    let keys: Vec<String> = rb.data_keys().into_iter().map(str::to_string).collect();
    if keys.contains(&pc_key) {
        return Err(PushTError::KeyExists { path: input.to_path_buf(), key: pc_key });
    }
    let state = rb.info("data/state")?.clone();
    if state.shape.len() != 2 || state.shape[1] < 5 {
        return Err(PushTError::BadShape {
            path: input.to_path_buf(),
            key: state.key.clone(),
            found: state.shape.iter().map(|&d| d as usize).collect(),
            expected: "(N, ≥5)".into(),
        });
    }
    if !matches!(state.dtype, Dtype::F32 | Dtype::F64) {
        return Err(PushTError::BadDtype {
            path: input.to_path_buf(),
            key: state.key.clone(),
            found: state.dtype.to_string(),
            expected: "<f4 or <f8".into(),
        });
    }
    let infos: Vec<ArrayInfo> = keys.iter().map(|k| rb.info(k).cloned()).collect::<Result<_, _>>()?;
    let chunks: BTreeMap<String, Vec<u64>> = infos
        .iter()
        .map(|i| (i.key.trim_start_matches("data/").to_string(), i.chunks.clone()))
        .collect();
    let opts = WriterOptions {
        overwrite: false,
        chunk_len_hint: Some(rb.n_steps() as u64),
        chunks,
        ..WriterOptions::default()
    };
    let writer = ReplayBufferWriter::create(output, opts)?;
    match write_all(&rb, writer, &infos, &state, cfg, seed, &mut progress) {
        Ok((n_steps, (cmin, csum, cmax))) => Ok(AttachSummary {
            input: input.to_path_buf(),
            output: output.to_path_buf(),
            n_episodes: rb.n_episodes(),
            n_steps,
            num_points: cfg.num_points,
            channels: cfg.channels(),
            copied_keys: keys,
            cropped_min: cmin,
            cropped_mean: csum as f64 / n_steps.max(1) as f64,
            cropped_max: cmax,
            wall_s: t0.elapsed().as_secs_f64(),
        }),
        Err(e) => {
            // The folder did not exist before this call: remove what was written.
            let _ = std::fs::remove_dir_all(output);
            Err(e)
        }
    }
}

/// Writes every episode and finishes the store; returns the steps and the (min, sum, max)
/// cropped point counts.
fn write_all(
    rb: &ReplayBuffer,
    mut writer: ReplayBufferWriter,
    infos: &[ArrayInfo],
    state: &ArrayInfo,
    cfg: &PointCloudConfig,
    seed: u64,
    progress: &mut impl FnMut(usize, usize),
) -> Result<(usize, (usize, usize, usize)), PushTError> {
    let total = rb.n_steps();
    let ch = cfg.channels();
    let pc_shape = [cfg.num_points as u64, ch as u64];
    let row_shapes: Vec<Vec<u64>> = infos.iter().map(|i| i.shape[1..].to_vec()).collect();
    let (mut cmin, mut csum, mut cmax) = (usize::MAX, 0usize, 0usize);
    let mut done = 0usize;
    for rows in rb.episode_ranges() {
        let cols: Vec<ColumnData> =
            infos.iter().map(|i| rb.read_rows_column(&i.key, rows.clone())).collect::<Result<_, _>>()?;
        let Some(si) = infos.iter().position(|i| i.key == state.key) else {
            return Err(PushTError::MissingKey { path: rb.path().to_path_buf(), key: state.key.clone() });
        };
        let states = states(&cols[si], state.row_len());
        let mut pcs = Vec::with_capacity(states.len() * cfg.num_points * ch);
        for (r, s) in states.iter().enumerate() {
            let row = rows.start + r;
            let bad = |e: PushTError| PushTError::BadRow {
                path: rb.path().to_path_buf(),
                key: state.key.clone(),
                row,
                message: e.to_string(),
            };
            let points = cropped_points(s, &cfg.camera, cfg.color).map_err(bad)?;
            let n = points.len() / ch;
            cmin = cmin.min(n);
            cmax = cmax.max(n);
            csum += n;
            let pc = farthest_point_sample(&points, ch, cfg.num_points, seed.wrapping_add(row as u64))
                .map_err(bad)?;
            pcs.extend_from_slice(&pc);
        }
        let mut fields: Vec<Field<'_>> = infos
            .iter()
            .zip(&cols)
            .zip(&row_shapes)
            .map(|((i, c), shape)| Field::new(i.key.trim_start_matches("data/"), shape, c.as_column()))
            .collect();
        fields.push(Field::new(POINT_CLOUD_KEY, &pc_shape, Column::F32(&pcs)));
        writer.append_episode(&fields)?;
        done += rows.len();
        progress(done, total);
    }
    writer.finish()?;
    Ok((done, (if done == 0 { 0 } else { cmin }, csum, cmax)))
}
