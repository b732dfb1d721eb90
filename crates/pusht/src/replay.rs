//! Replaying recorded actions (library side of `diffpolicy pusht replay`).
//!
//! An episode is replayed from its first recorded state with all velocities zero and no contact
//! history ([`crate::env::PushTEnv::set_state_exact`]); each action is one 10-substep env step.
//! [`replay_safetensors`] does this for every episode prefix `E` of a safetensors file that has
//! both `E.states` (N+1, 5) and `E.actions` (N, 2), and writes `E.states` (N+1, 5, f64) and
//! `E.coverage` (N, f64) to the output file, in sorted key order.
use crate::env::PushTEnv;
use crate::error::PushTError;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::BTreeMap;
use std::path::Path;

/// What [`replay_safetensors`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplaySummary {
    /// Episode prefixes replayed, sorted.
    pub episodes: Vec<String>,
    /// Actions applied in total.
    pub steps: usize,
    /// Per episode: the largest coverage reached.
    pub max_coverage: Vec<f64>,
    /// Per episode: the first step index (0-based) whose coverage exceeded 0.95, if any.
    pub first_success: Vec<Option<usize>>,
}

/// Replays `actions` from `state0` (raw state; velocities zero). Returns the N+1 raw states
/// (including `state0` as placed) and the N coverages after each action.
pub fn replay_actions(state0: [f64; 5], actions: &[[f64; 2]]) -> (Vec<[f64; 5]>, Vec<f64>) {
    let mut env = PushTEnv::default();
    env.set_state_exact(state0);
    let mut states = Vec::with_capacity(actions.len() + 1);
    let mut cov = Vec::with_capacity(actions.len());
    states.push(env.raw_state());
    for a in actions {
        let info = env.step(*a);
        states.push(env.raw_state());
        cov.push(info.coverage);
    }
    (states, cov)
}

/// An (N, `cols`) F64 or F32 tensor as f64 values, row-major; errors name the file and key.
pub(crate) fn read_f64_matrix(path: &Path, view: &TensorView, key: &str, cols: usize) -> Result<Vec<f64>, PushTError> {
    let shape = view.shape().to_vec();
    if shape.len() != 2 || shape[1] != cols {
        return Err(PushTError::BadShape { path: path.into(), key: key.into(), found: shape, expected: format!("(N, {cols})") });
    }
    let data = view.data();
    let out: Vec<f64> = match view.dtype() {
        Dtype::F64 => data.chunks_exact(8).map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])).collect(),
        Dtype::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64).collect(),
        other => {
            return Err(PushTError::BadDtype {
                path: path.into(),
                key: key.into(),
                found: format!("{other:?}"),
                expected: "F64 or F32".into(),
            })
        }
    };
    Ok(out)
}

/// Replays every episode of `input` and writes states and coverage to `output`.
pub fn replay_safetensors(input: &Path, output: &Path) -> Result<ReplaySummary, PushTError> {
    let bytes = std::fs::read(input).map_err(|source| PushTError::Io { path: input.into(), source })?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| PushTError::Safetensors { path: input.into(), message: e.to_string() })?;
    let names: Vec<String> = st.names().into_iter().cloned().collect();
    let mut prefixes: Vec<String> = names
        .iter()
        .filter_map(|n| n.strip_suffix(".states").map(str::to_string))
        .filter(|p| names.iter().any(|n| *n == format!("{p}.actions")))
        .collect();
    prefixes.sort();
    if prefixes.is_empty() {
        // Point at the first missing half if one exists, else report no episodes.
        if let Some(p) = names.iter().filter_map(|n| n.strip_suffix(".states")).next() {
            return Err(PushTError::MissingKey { path: input.into(), key: format!("{p}.actions") });
        }
        if let Some(p) = names.iter().filter_map(|n| n.strip_suffix(".actions")).next() {
            return Err(PushTError::MissingKey { path: input.into(), key: format!("{p}.states") });
        }
        return Err(PushTError::NoEpisodes { path: input.into() });
    }
    let mut episodes = Vec::with_capacity(prefixes.len());
    for p in &prefixes {
        let skey = format!("{p}.states");
        let akey = format!("{p}.actions");
        let sv = st.tensor(&skey).map_err(|_| PushTError::MissingKey { path: input.into(), key: skey.clone() })?;
        let av = st.tensor(&akey).map_err(|_| PushTError::MissingKey { path: input.into(), key: akey.clone() })?;
        let states = read_f64_matrix(input, &sv, &skey, 5)?;
        let actions = read_f64_matrix(input, &av, &akey, 2)?;
        let n = actions.len() / 2;
        if states.len() / 5 != n + 1 {
            return Err(PushTError::BadShape {
                path: input.into(),
                key: skey,
                found: sv.shape().to_vec(),
                expected: format!("({}, 5) for {n} actions", n + 1),
            });
        }
        let s0 = [states[0], states[1], states[2], states[3], states[4]];
        let acts: Vec<[f64; 2]> = actions.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
        episodes.push((p.clone(), s0, acts));
    }
    replay_and_write(input, &episodes, output)
}

/// Replays episodes of a zarr replay buffer (all, or only `episode`) from their first stored
/// state and writes `episode_{i}.states` and `episode_{i}.coverage` to `output`.
pub fn replay_zarr(input: &Path, episode: Option<usize>, output: &Path) -> Result<ReplaySummary, PushTError> {
    let n = diffpolicy_replay_buffer::ReplayBuffer::open(input)?.n_episodes();
    let indices: Vec<usize> = match episode {
        Some(i) => vec![i],
        None => (0..n).collect(),
    };
    let mut episodes = Vec::with_capacity(indices.len());
    for i in indices {
        let (states, actions) = crate::demos::read_episode(input, i)?;
        let s0 = *states.first().ok_or(PushTError::NoEpisodes { path: input.into() })?;
        episodes.push((format!("episode_{i}"), s0, actions));
    }
    replay_and_write(input, &episodes, output)
}

/// Replays `(prefix, state0, actions)` episodes and writes `prefix.states` (N+1, 5) and
/// `prefix.coverage` (N), float64, to `output`.
fn replay_and_write(input: &Path, episodes: &[(String, [f64; 5], Vec<[f64; 2]>)], output: &Path) -> Result<ReplaySummary, PushTError> {
    let mut out: BTreeMap<String, (Vec<usize>, Vec<u8>)> = BTreeMap::new();
    let mut summary = ReplaySummary { episodes: Vec::new(), steps: 0, max_coverage: Vec::new(), first_success: Vec::new() };
    for (p, s0, acts) in episodes {
        let n = acts.len();
        let (rs, cov) = replay_actions(*s0, acts);
        let sbytes: Vec<u8> = rs.iter().flatten().flat_map(|x| x.to_le_bytes()).collect();
        let cbytes: Vec<u8> = cov.iter().flat_map(|x| x.to_le_bytes()).collect();
        out.insert(format!("{p}.states"), (vec![n + 1, 5], sbytes));
        out.insert(format!("{p}.coverage"), (vec![n], cbytes));
        summary.episodes.push(p.clone());
        summary.steps += n;
        summary.max_coverage.push(cov.iter().copied().fold(0.0, f64::max));
        summary.first_success.push(cov.iter().position(|&c| c > crate::coverage::SUCCESS_THRESHOLD));
    }
    let mut views = Vec::new();
    for (k, (shape, data)) in &out {
        let view = TensorView::new(Dtype::F64, shape.clone(), data)
            .map_err(|e| PushTError::Safetensors { path: output.into(), message: e.to_string() })?;
        views.push((k.clone(), view));
    }
    let mut meta = std::collections::HashMap::new();
    meta.insert("source".to_string(), input.display().to_string());
    let bytes = safetensors::tensor::serialize(views, &Some(meta))
        .map_err(|e| PushTError::Safetensors { path: output.into(), message: e.to_string() })?;
    std::fs::write(output, bytes).map_err(|source| PushTError::Io { path: output.into(), source })?;
    Ok(summary)
}
