//! The four robomimic tasks as diffusion_policy trains on them: the robosuite environment, the
//! low-dim observation keys in diffusion_policy's order, the arms, and the reference's episode
//! limits (diffusion_policy's `config/task/<task>_lowdim*.yaml`: 400 steps for the proficient
//! `ph` data and 500 for the mixed `mh` data of Lift, Can and Square; 700 for Transport).
use serde::{Deserialize, Serialize};

/// A robomimic task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    Lift,
    Can,
    Square,
    Transport,
}

impl Task {
    /// All four, in the paper's order of difficulty.
    pub const ALL: [Task; 4] = [Task::Lift, Task::Can, Task::Square, Task::Transport];

    /// The name the worker protocol and the TOML use.
    pub fn name(self) -> &'static str {
        match self {
            Task::Lift => "lift",
            Task::Can => "can",
            Task::Square => "square",
            Task::Transport => "transport",
        }
    }

    /// robosuite's environment class (`env_args.env_name` of a robomimic file).
    pub fn env_name(self) -> &'static str {
        match self {
            Task::Lift => "Lift",
            Task::Can => "PickPlaceCan",
            Task::Square => "NutAssemblySquare",
            Task::Transport => "TwoArmTransport",
        }
    }

    /// The task of a robomimic file's `env_name`.
    pub fn from_env_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.env_name() == name)
    }

    /// Arms (Panda robots): 2 for Transport.
    pub fn arms(self) -> usize {
        if self == Task::Transport {
            2
        } else {
            1
        }
    }

    /// The environment's action width: 7 per arm (position, rotation, gripper).
    pub fn env_action_dim(self) -> usize {
        7 * self.arms()
    }

    /// diffusion_policy's low-dim observation keys, concatenated in this order.
    pub fn lowdim_keys(self) -> Vec<String> {
        let mut keys = vec!["object".to_string()];
        for r in 0..self.arms() {
            keys.extend(["eef_pos", "eef_quat", "gripper_qpos"].map(|k| format!("robot{r}_{k}")));
        }
        keys
    }

    /// The reference's episode limit for data of `style` (`ph` or `mh`).
    pub fn max_steps(self, style: &str) -> usize {
        match (self, style) {
            (Task::Transport, _) => 700,
            (_, "mh") => 500,
            _ => 400,
        }
    }

    /// The camera rollout videos are rendered from.
    pub fn video_camera(self) -> &'static str {
        if self == Task::Transport {
            "shouldercamera0"
        } else {
            "agentview"
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Task {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|t| t.name() == s).ok_or_else(|| format!("unknown robomimic task `{s}`: one of lift, can, square, transport"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lowdim_keys_are_diffusion_policys() {
        assert_eq!(Task::Can.lowdim_keys(), ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]);
        assert_eq!(Task::Transport.lowdim_keys().len(), 7);
        assert_eq!(Task::from_env_name("NutAssemblySquare"), Some(Task::Square));
        assert_eq!("transport".parse::<Task>(), Ok(Task::Transport));
        assert!("tool_hang".parse::<Task>().unwrap_err().contains("tool_hang"));
        assert_eq!((Task::Square.max_steps("ph"), Task::Square.max_steps("mh"), Task::Transport.max_steps("ph")), (400, 500, 700));
    }
}
