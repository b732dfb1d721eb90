//! Writes two PNGs into the directory given as the first argument (default `.`):
//! `obstacle_demos.png` (40 scripted demos, coloured by side) and `obstacle_mean_of_modes.png`
//! (open-loop replays of single demos next to the average of a left and a right demo, the
//! action a BC-MSE policy would regress to).
//!
//! `cargo run -p diffpolicy-obstacle --example obstacle_plots -- out/`
use std::path::PathBuf;

use diffpolicy_obstacle::{
    generate_demos, plot_demos, plot_rollouts, ObstacleConfig, ObstacleEnv, Side,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| ".".into()));
    let cfg = ObstacleConfig::default();
    let demos = generate_demos(&cfg, 40, 0);
    plot_demos(
        &dir.join("obstacle_demos.png"),
        &cfg,
        &demos,
        "scripted demos",
    )?;

    let replay = |seed: u64, actions: &[[f32; 2]]| {
        let mut env = ObstacleEnv::new(cfg.clone());
        env.reset(seed);
        for &a in actions {
            if env.step(a).done {
                break;
            }
        }
        (env.trajectory().to_vec(), env.outcome().success)
    };
    let (left, right): (Vec<_>, Vec<_>) = demos.iter().partition(|d| d.side == Side::Left);
    let mut rollouts = Vec::new();
    for (l, r) in left.iter().zip(&right).take(8) {
        let n = l.len().max(r.len());
        let mean: Vec<[f32; 2]> = (0..n)
            .map(|t| {
                let (a, b) = (l.actions[t.min(l.len() - 1)], r.actions[t.min(r.len() - 1)]);
                [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0]
            })
            .collect();
        rollouts.push(replay(l.seed, &l.actions));
        rollouts.push(replay(r.seed, &r.actions));
        rollouts.push(replay(l.seed, &mean));
    }
    plot_rollouts(
        &dir.join("obstacle_mean_of_modes.png"),
        &cfg,
        &rollouts,
        "demos vs mean of modes",
    )?;
    println!(
        "wrote {}/obstacle_demos.png and obstacle_mean_of_modes.png",
        dir.display()
    );
    Ok(())
}
