//! LeRobot diffusion-policy checkpoints (`pretrained_model/`, lerobot 0.4.x; docs/INTEROP.md),
//! run with exactly LeRobot's numerics on our networks.
//!
//! A LeRobot `DiffusionPolicy` (Chi et al., RSS 2023, as ported by LeRobot) computes one action
//! chunk from an observation window of n_obs_steps = To steps:
//! 1. normalize every input feature (preprocessor): MIN_MAX x̂ = 2(x − min)/d − 1 with
//!    d = max − min, or eps where max = min; MEAN_STD x̂ = (x − mean)/(std + eps); IDENTITY x̂ = x;
//! 2. encode the images of all steps and cameras through `diffusion.rgb_encoder` (one batched
//!    call, or one per camera with `use_separate_rgb_encoder_per_camera`), each to 2K features;
//! 3. global condition, per step [state ‖ camera₀ ‖ camera₁ ‖ … ‖ env_state] (cameras in
//!    `input_features` order), flattened over the To steps: G = To·(D_s + N_cam·2K + D_env);
//! 4. sample x₀ from x_T (given, or N(0, I)) with the DDPM or DDIM scheduler over
//!    `num_inference_steps`, the network `diffusion.unet` predicting ε or x₀;
//! 5. keep steps [To − 1, To − 1 + n_action_steps) and unnormalize (postprocessor): MIN_MAX
//!    x = (x̂ + 1)/2·d + min, MEAN_STD x = x̂·std + mean.
//!
//! Two layouts of the normalization statistics are read:
//! - current: `policy_preprocessor.json` / `policy_postprocessor.json` name their
//!   `normalizer_processor` / `unnormalizer_processor` steps' `state_file`
//!   (`policy_preprocessor_step_3_normalizer_processor.safetensors`, keys `observation.state.min`,
//!   …) and `eps`;
//! - older (before LeRobot PR #1452): buffers inside model.safetensors,
//!   `normalize_inputs.buffer_observation_state.min`, `unnormalize_outputs.buffer_action.max`, …,
//!   applied as MIN_MAX x̂ = ((x − min)/(max − min + 1e-8))·2 − 1, MEAN_STD
//!   x̂ = (x − mean)/(std + 1e-8), and unnormalized without eps.
//!
//! LeRobot's U-Net is diffusion_policy's `ConditionalUnet1D` with other key names, mapped here
//! ([`unet_key_from_lerobot`]): a residual block's `conv1`/`conv2` are our `blocks.0`/`blocks.1`,
//! and its down/up samplers are bare convolutions (`down_modules.i.2.weight`) where ours wrap
//! them (`down_modules.i.2.conv.weight`). The step encoder (`diffusion_step_encoder.{1,3}`),
//! `cond_encoder.1`, `residual_conv` and `final_conv` have the same names. The encoder's keys
//! are LeRobot's own.
//!
//! Every `config.json` field that changes the computation is mapped, and values this port does
//! not implement are refused with an error naming the field (see [`LeRobotConfig::from_json`]).
mod config;
mod keys;
mod model;
mod native;
mod normalizer;

pub use config::*;
pub use keys::*;
pub use model::*;
pub use normalizer::*;

/// The weights file of a `pretrained_model/` directory.
pub const MODEL_FILE: &str = "model.safetensors";
/// The config file of a `pretrained_model/` directory.
pub const CONFIG_FILE: &str = "config.json";
/// The input key LeRobot requires: the robot state.
pub const STATE_KEY: &str = "observation.state";
/// The environment-state input key.
pub const ENV_STATE_KEY: &str = "observation.environment_state";
/// The output key.
pub const ACTION_KEY: &str = "action";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unet_keys_round_trip() {
        for (theirs, ours) in [
            ("down_modules.0.0.conv1.block.0.weight", "down_modules.0.0.blocks.0.block.0.weight"),
            ("up_modules.1.1.conv2.block.1.bias", "up_modules.1.1.blocks.1.block.1.bias"),
            ("mid_modules.0.conv1.block.0.weight", "mid_modules.0.blocks.0.block.0.weight"),
            ("down_modules.1.2.weight", "down_modules.1.2.conv.weight"),
            ("up_modules.0.2.bias", "up_modules.0.2.conv.bias"),
            ("down_modules.0.0.cond_encoder.1.weight", "down_modules.0.0.cond_encoder.1.weight"),
            ("final_conv.0.block.0.weight", "final_conv.0.block.0.weight"),
            ("diffusion_step_encoder.3.bias", "diffusion_step_encoder.3.bias"),
        ] {
            assert_eq!(unet_key_from_lerobot(theirs), ours);
            assert_eq!(unet_key_to_lerobot(ours), theirs);
        }
    }
}
