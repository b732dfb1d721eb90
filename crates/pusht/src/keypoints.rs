//! diffusion_policy's 9-keypoint low-dimensional observation (`PushTKeypointsEnv`).
//!
//! DP samples 9 block keypoints once (farthest-point sampling over the rendered T with
//! `default_rng(0)`, plus U(0,1) jitter; docs/PUSHT.md §1).
//! The block-local keypoints below are copied at full precision from
//! the shared data's `dataset_info.json::local_keypoint_map_block`. A world keypoint is
//! `R(angle)·kp + block_position` (skimage `AffineTransform(rotation, translation)`), and the
//! observation is `[x0, y0, …, x8, y8, agent_x, agent_y]` (20 values).
use crate::geometry::to_world;

/// Block-local keypoints (full precision, from dataset_info.json).
pub const LOCAL_KEYPOINTS_BLOCK: [[f64; 2]; 9] = [
    [9.269786713763871, 90.04097352393619],
    [-60.983472364471474, -1.1867297607997276],
    [60.91275557727772, -1.3933642242328201],
    [-0.2705034390160016, 25.54362499146542],
    [-14.064927576212233, 122.81585355412153],
    [39.002738500170146, 32.857404276587566],
    [-39.966414424694534, 32.729655446429945],
    [-16.82434437939744, 62.86317892234989],
    [23.54146122024909, -1.7002881094626152],
];

/// Agent-local keypoints (DP computes them but its obs only uses the agent position).
pub const LOCAL_KEYPOINTS_AGENT: [[f64; 2]; 3] = [
    [-9.57731277880234, 3.028319671145463],
    [14.124283276499565, -2.32937558530637],
    [-1.35281048842575, -14.384614888518746],
];

/// Length of DP's keypoint observation.
pub const KEYPOINT_OBS_DIM: usize = 20;

/// The 9 world-frame block keypoints for a block at `(x, y, angle)`.
pub fn block_keypoints(pose: [f64; 3]) -> [[f64; 2]; 9] {
    LOCAL_KEYPOINTS_BLOCK.map(|kp| to_world(pose, kp))
}

/// DP's 20-d observation from the raw 5-d state `[agent_x, agent_y, block_x, block_y, angle]`.
pub fn keypoint_obs(state: &[f64; 5]) -> [f64; KEYPOINT_OBS_DIM] {
    let kps = block_keypoints([state[2], state[3], state[4]]);
    let mut out = [0.0; KEYPOINT_OBS_DIM];
    for (i, kp) in kps.iter().enumerate() {
        out[2 * i] = kp[0];
        out[2 * i + 1] = kp[1];
    }
    out[18] = state[0];
    out[19] = state[1];
    out
}
