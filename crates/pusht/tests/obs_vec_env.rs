//! Observations and the vectorized env.
mod common;
use common::zarr::read_array;
use common::*;
use diffpolicy_pusht::keypoints::keypoint_obs;
use diffpolicy_pusht::{EnvConfig, ObsType, Observation, PushTEnv, VecPushT};

#[test]
fn keypoint_obs_matches_dataset() {
    let root = dataset_path();
    let state = read_array(&root.join("data/state")).f32s();
    let kp = read_array(&root.join("data/keypoint")).f32s();
    let n = state.len() / 5;
    let mut worst: f64 = 0.0;
    for t in 0..n {
        let s: [f64; 5] = std::array::from_fn(|k| state[5 * t + k] as f64);
        let o = keypoint_obs(&s);
        for k in 0..18 {
            worst = worst.max((o[k] - kp[18 * t + k] as f64).abs());
        }
        assert_eq!(o[18], s[0]);
        assert_eq!(o[19], s[1]);
    }
    println!("KEYPOINTS worst abs diff vs dataset (f32 states): {worst:.3e}");
    assert!(worst < 1e-3, "{worst}");
}

#[test]
fn state_obs_wraps_angle() {
    let mut env = PushTEnv::default();
    let raw = env.reset(0);
    let obs = env.state_obs();
    assert!(raw[4] < 0.0);
    assert!((obs[4] - (raw[4] + 2.0 * std::f64::consts::PI)).abs() < 1e-12);
    match env.observe(ObsType::State) {
        Ok(Observation::State(s)) => assert_eq!(s, obs),
        other => panic!("{other:?}"),
    }
    match env.observe(ObsType::Pixels) {
        Ok(Observation::Pixels(p)) => assert_eq!(p.len(), 96 * 96 * 3),
        other => panic!("{other:?}"),
    }
}

#[test]
fn vec_env_matches_single_envs_and_tracks_done() {
    let n = 4;
    let mut venv = VecPushT::new(n, EnvConfig::default());
    let seeds = [3u64, 1, 4, 1];
    venv.reset(&seeds).expect("reset");
    let mut singles: Vec<PushTEnv> = seeds
        .iter()
        .map(|&s| {
            let mut e = PushTEnv::default();
            e.reset(s);
            e
        })
        .collect();
    for t in 0..310 {
        let actions: Vec<[f64; 2]> = (0..n).map(|i| [100.0 + 30.0 * i as f64 + t as f64 % 50.0, 200.0 + (t * 7 % 90) as f64]).collect();
        let was_done = venv.done().to_vec();
        let infos = venv.step(&actions).expect("step");
        for i in 0..n {
            if was_done[i] {
                assert!(infos[i].is_none());
                continue;
            }
            let si = singles[i].step(actions[i]);
            assert_eq!(infos[i], Some(si));
            assert_eq!(venv.raw_states()[i], singles[i].raw_state());
        }
    }
    assert!(venv.all_done(), "every env hits the 300-step limit or succeeds");
    assert!(venv.max_reward().iter().all(|r| (0.0..=1.0).contains(r)));
    assert!(venv.step(&[[0.0, 0.0]]).is_err(), "wrong batch size is an error");
}
