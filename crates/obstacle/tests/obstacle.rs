use diffpolicy_obstacle::*;

fn cfg() -> ObstacleConfig {
    ObstacleConfig::default()
}

/// Replays `actions` open-loop from `reset(seed)`, returning the env.
fn replay(cfg: &ObstacleConfig, seed: u64, actions: &[[f32; 2]]) -> ObstacleEnv {
    let mut env = ObstacleEnv::new(cfg.clone());
    env.reset(seed);
    for &a in actions {
        if env.step(a).done {
            break;
        }
    }
    env
}

#[test]
fn default_config_is_valid_and_serde_round_trips() {
    let c = cfg();
    assert_eq!(c.validate(), Ok(()));
    let json = serde_json::to_string(&c).unwrap();
    assert_eq!(serde_json::from_str::<ObstacleConfig>(&json).unwrap(), c);
    let partial: ObstacleConfig = serde_json::from_str(r#"{"max_steps": 50}"#).unwrap();
    assert_eq!(partial.max_steps, 50);
    assert_eq!(partial.obstacle_radius, c.obstacle_radius);
    assert!(serde_json::from_str::<ObstacleConfig>(r#"{"max_stepz": 50}"#).is_err());
    assert!(ObstacleConfig {
        max_speed: 0.0,
        ..c.clone()
    }
    .validate()
    .is_err());
    assert!(ObstacleConfig {
        demo_side_offset: 0.3,
        ..c.clone()
    }
    .validate()
    .is_err());
    assert!(ObstacleConfig {
        start_center: [0.0, -0.3],
        ..c.clone()
    }
    .validate()
    .is_err());
    assert!(ObstacleConfig {
        goal_radius: f32::NAN,
        ..c
    }
    .validate()
    .is_err());
    assert_eq!(serde_json::to_string(&Side::Left).unwrap(), r#""left""#);
    assert_eq!(serde_json::to_string(&Side::None).unwrap(), r#""none""#);
}

#[test]
fn demos_are_seeded_deterministic() {
    let a = generate_demos(&cfg(), 20, 7);
    assert_eq!(a, generate_demos(&cfg(), 20, 7));
    assert_ne!(a, generate_demos(&cfg(), 20, 8));
    assert_eq!(a[..5], generate_demos(&cfg(), 5, 7)[..]);
    for d in &a {
        assert_eq!(d.obs.len(), d.actions.len());
    }
}

#[test]
fn demos_are_about_half_left_half_right() {
    let demos = generate_demos(&cfg(), 200, 0);
    let left = demos.iter().filter(|d| d.side == Side::Left).count() as f64 / 200.0;
    let right = demos.iter().filter(|d| d.side == Side::Right).count() as f64 / 200.0;
    assert!((0.35..=0.65).contains(&left), "left fraction {left}");
    assert!((0.35..=0.65).contains(&right), "right fraction {right}");
}

#[test]
fn start_does_not_reveal_the_side() {
    let demos = generate_demos(&cfg(), 400, 1);
    let mean_x = |side: Side| {
        let xs: Vec<f32> = demos
            .iter()
            .filter(|d| d.side == side)
            .map(|d| d.obs[0][0])
            .collect();
        xs.iter().sum::<f32>() / xs.len() as f32
    };
    // The start is U(-0.1, 0.1) regardless of side: the means agree to sampling noise.
    assert!((mean_x(Side::Left) - mean_x(Side::Right)).abs() < 0.02);
}

#[test]
fn demos_succeed_when_replayed_open_loop() {
    let c = cfg();
    let demos = generate_demos(&c, 200, 3);
    for (i, d) in demos.iter().enumerate() {
        let mut env = ObstacleEnv::new(c.clone());
        assert_eq!(env.reset(d.seed), d.obs[0]);
        for (t, &a) in d.actions.iter().enumerate() {
            assert_eq!(
                env.obs(),
                d.obs[t],
                "demo {i} step {t}: obs recorded before the action"
            );
            env.step(a);
        }
        let o = env.outcome();
        assert!(o.success && !o.collided, "demo {i}: {o:?}");
        assert_eq!(o.side, d.side, "demo {i}");
        assert_eq!(o.steps, d.len());
        assert!((38..=60).contains(&d.len()), "demo {i} length {}", d.len());
        assert_eq!(env.trajectory().len(), d.len() + 1);
    }
}

#[test]
fn going_straight_up_collides() {
    let c = cfg();
    let mut env = ObstacleEnv::new(c.clone());
    let [x, _] = env.reset(11);
    let mut last = None;
    for _ in 0..c.max_steps {
        let r = env.step([x, c.goal_center[1]]);
        last = Some(r);
        if r.done {
            break;
        }
    }
    let r = last.unwrap();
    assert!(r.done && r.collided && !r.success);
    let o = env.outcome();
    assert_eq!(o.side, Side::None);
    assert!(o.steps < 30);
    // The agent stops at the contact point, not inside the obstacle.
    let p = env.obs();
    let reach = c.obstacle_radius + c.agent_radius;
    assert!((p[0].hypot(p[1]) - reach).abs() < 1e-4, "{p:?}");
    // Stepping a finished episode is a no-op.
    assert_eq!(env.step([1.0, 1.0]), r);
    assert_eq!(env.outcome(), o);
}

#[test]
fn mean_of_left_and_right_demo_collides() {
    // What BC-MSE learns where the demos disagree: the average of the two modes.
    let c = cfg();
    let demos = generate_demos(&c, 60, 5);
    let left: Vec<_> = demos.iter().filter(|d| d.side == Side::Left).collect();
    let right: Vec<_> = demos.iter().filter(|d| d.side == Side::Right).collect();
    assert!(left.len() >= 10 && right.len() >= 10);
    for (l, r) in left.iter().zip(&right).take(10) {
        let n = l.len().max(r.len());
        let at = |d: &Demo, t: usize| d.actions[t.min(d.len() - 1)];
        let mean: Vec<[f32; 2]> = (0..n)
            .map(|t| {
                let (a, b) = (at(l, t), at(r, t));
                [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0]
            })
            .collect();
        let o = replay(&c, l.seed, &mean).outcome();
        assert!(o.collided && !o.success, "{o:?}");
        // Each mode on its own is fine.
        assert!(replay(&c, l.seed, &l.actions).outcome().success);
    }
}

#[test]
fn non_finite_action_stays_put() {
    let mut env = ObstacleEnv::new(cfg());
    let p = env.reset(2);
    let r = env.step([f32::NAN, 0.0]);
    assert_eq!(r.obs, p);
    assert!(!r.done);
    let r = env.step([f32::INFINITY, 5.0]);
    assert_eq!(r.obs, p);
}

#[test]
fn timeout_ends_the_episode() {
    let c = ObstacleConfig {
        max_steps: 5,
        ..cfg()
    };
    let mut env = ObstacleEnv::new(c);
    let p = env.reset(0);
    let results: Vec<_> = (0..5).map(|_| env.step(p)).collect();
    assert!(results[..4].iter().all(|r| !r.done));
    assert!(results[4].done && !results[4].success && !results[4].collided);
    assert_eq!(env.outcome().steps, 5);
}

#[test]
fn vec_env_equals_single_envs() {
    let c = cfg();
    let demos = generate_demos(&c, 6, 9);
    let seeds: Vec<u64> = demos.iter().map(|d| d.seed).collect();
    // Mix demo actions (succeed) with straight-up actions (collide) so envs finish at different times.
    let action = |i: usize, t: usize, obs: [f32; 2]| {
        if i % 3 == 2 {
            [obs[0], 1.0]
        } else {
            demos[i].actions[t.min(demos[i].len() - 1)]
        }
    };
    let mut venv = VecObstacleEnv::new(c.clone(), 1);
    let obs0 = venv.reset_all(&seeds);
    assert_eq!(venv.len(), 6);
    let mut singles: Vec<ObstacleEnv> = seeds
        .iter()
        .map(|&s| {
            let mut e = ObstacleEnv::new(c.clone());
            e.reset(s);
            e
        })
        .collect();
    assert_eq!(obs0, singles.iter().map(|e| e.obs()).collect::<Vec<_>>());
    let mut t = 0;
    while !venv.all_done() {
        let obs = venv.obs();
        let actions: Vec<_> = (0..6).map(|i| action(i, t, obs[i])).collect();
        let active = venv.active();
        let batched = venv.step(&actions);
        for i in 0..6 {
            assert_eq!(active[i], !singles[i].is_done());
            assert_eq!(batched[i], singles[i].step(actions[i]), "env {i} step {t}");
        }
        t += 1;
        assert!(t <= c.max_steps);
    }
    for (i, e) in singles.iter().enumerate() {
        assert_eq!(venv.outcomes()[i], e.outcome());
        assert_eq!(venv.envs()[i].trajectory(), e.trajectory());
    }
    let outcomes = venv.outcomes();
    assert!(outcomes[0].success && outcomes[2].collided);
    assert!(venv.active().iter().all(|a| !a));
}

#[test]
fn plots_write_non_empty_pngs() {
    let c = cfg();
    let dir = tempfile::tempdir().unwrap();
    let demos = generate_demos(&c, 20, 4);
    let demo_png = dir.path().join("nested/demos.png");
    plot_demos(&demo_png, &c, &demos, "obstacle demos").unwrap();

    let mut rollouts: Vec<(Vec<[f32; 2]>, bool)> = demos
        .iter()
        .take(6)
        .map(|d| {
            let env = replay(&c, d.seed, &d.actions);
            (env.trajectory().to_vec(), env.outcome().success)
        })
        .collect();
    let mut env = ObstacleEnv::new(c.clone());
    let [x, _] = env.reset(1);
    while !env.step([x, 1.0]).done {}
    rollouts.push((env.trajectory().to_vec(), env.outcome().success));
    let rollout_png = dir.path().join("rollouts.png");
    plot_rollouts(&rollout_png, &c, &rollouts, "rollouts").unwrap();

    for p in [&demo_png, &rollout_png] {
        let bytes = std::fs::read(p).unwrap();
        assert!(bytes.len() > 1000, "{p:?}: {} bytes", bytes.len());
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    }
    // A path the encoder cannot write is an error, not a panic.
    assert!(plot_rollouts(&dir.path().join("x.unknown-ext"), &c, &rollouts, "t").is_err());
}
