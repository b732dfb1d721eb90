//! The two non-diffusion baselines of the Push-T comparison: LSTM-GMM (robomimic BC-RNN-GMM)
//! and IBC (energy MLP + derivative-free optimisation). Small networks, tiny synthetic tasks.
use diffpolicy::data::normalizer::LinearNormalizer;
use diffpolicy::diffusion::TorchNoise;
use diffpolicy::policy::ibc::{IbcConfig, IbcPolicy};
use diffpolicy::policy::lstm_gmm::{gmm_log_prob, gmm_sample, sample_categorical, GmmParams, LstmGmmConfig, LstmGmmPolicy};
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor};

/// libtorch's generator is global and the tests of this binary run on parallel threads: every
/// test that draws random numbers holds this lock so its seed fixes its draws. One intra-op
/// thread keeps the small tests fast on a shared machine.
fn seeded(seed: i64) -> std::sync::MutexGuard<'static, ()> {
    let guard = diffpolicy::torch_rng_lock();
    tch::set_num_threads(1);
    tch::manual_seed(seed);
    guard
}

fn vecf(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.to_kind(Kind::Float).flatten(0, -1)).unwrap()
}

fn normalizer(obs: &Tensor, action: &Tensor) -> LinearNormalizer {
    let (o, a) = (vecf(obs), vecf(action));
    let (do_, da) = (*obs.size().last().unwrap() as usize, *action.size().last().unwrap() as usize);
    LinearNormalizer::fit_fields(&[("obs", &o, do_), ("action", &a, da)]).unwrap()
}

fn tensor(v: &[f32], shape: &[i64]) -> Tensor {
    Tensor::from_slice(v).reshape(shape)
}

// ------------------------------------------------------------------------------------------
// GMM maths

#[test]
fn gmm_log_prob_matches_hand_computed_mixture() {
    // One standard normal in 1-d at 0: −½ ln 2π.
    let lp = gmm_log_prob(&tensor(&[0.0], &[1, 1]), &tensor(&[1.0], &[1, 1]), &tensor(&[0.0], &[1]), &tensor(&[0.0], &[1]))
        .unwrap();
    assert!((lp.double_value(&[]) + 0.918_938_533_204_672_7).abs() < 1e-6);

    // Two modes in 2-d, written out as Σ_k π_k Π_d N(x_d; μ_kd, σ_kd).
    let means = [[0.0f64, 0.0], [1.0, -1.0]];
    let stds = [[1.0f64, 0.5], [0.2, 2.0]];
    let logits = [0.3f64, -0.7];
    let x = [0.5f64, -0.2];
    let z: f64 = logits.iter().map(|l| l.exp()).sum();
    let pdf = |x: f64, m: f64, s: f64| (-(x - m) * (x - m) / (2.0 * s * s)).exp() / (s * (2.0 * std::f64::consts::PI).sqrt());
    let p: f64 = (0..2).map(|k| logits[k].exp() / z * pdf(x[0], means[k][0], stds[k][0]) * pdf(x[1], means[k][1], stds[k][1])).sum();
    let flat = |a: [[f64; 2]; 2]| a.iter().flatten().map(|&v| v as f32).collect::<Vec<_>>();
    let got = gmm_log_prob(
        &tensor(&flat(means), &[1, 2, 2]),
        &tensor(&flat(stds), &[1, 2, 2]),
        &tensor(&[0.3, -0.7], &[1, 2]),
        &tensor(&[0.5, -0.2], &[1, 2]),
    )
    .unwrap();
    assert_eq!(got.size(), vec![1]);
    let got = got.double_value(&[0]);
    assert!((got - p.ln()).abs() < 1e-5, "log-prob {got} vs hand-computed {}", p.ln());

    // Far from every mode the naive sum underflows in f32; logsumexp must not.
    let far = gmm_log_prob(
        &tensor(&flat(means), &[1, 2, 2]),
        &tensor(&[1e-2, 1e-2, 1e-2, 1e-2], &[1, 2, 2]),
        &tensor(&[0.0, 0.0], &[1, 2]),
        &tensor(&[3.0, 3.0], &[1, 2]),
    )
    .unwrap()
    .double_value(&[0]);
    assert!(far.is_finite() && far < -1e4, "far log-prob {far}");

    // Shape errors are errors, not panics.
    assert!(gmm_log_prob(&tensor(&[0.0; 4], &[1, 2, 2]), &tensor(&[1.0; 4], &[1, 2, 2]), &tensor(&[0.0; 3], &[1, 3]), &tensor(&[0.0; 2], &[1, 2])).is_err());
}

#[test]
fn categorical_sampler_follows_the_probabilities() {
    let _g = seeded(3);
    let probs = tensor(&[0.7, 0.0, 0.3], &[1, 3]);
    let idx = sample_categorical(&probs, 20_000, &mut TorchNoise).unwrap();
    let v = Vec::<i64>::try_from(&idx.flatten(0, -1)).unwrap();
    let share = |k| v.iter().filter(|&&i| i == k).count() as f64 / v.len() as f64;
    assert!((share(0) - 0.7).abs() < 0.02 && share(1) == 0.0 && (share(2) - 0.3).abs() < 0.02, "{} {} {}", share(0), share(1), share(2));
}

#[test]
fn gmm_sample_picks_modes_by_weight() {
    let _g = seeded(5);
    let n = 4000;
    // Mode 0 at (1, 1) with weight 0.8, mode 1 at (−1, 0) with weight 0.2; tiny stds.
    let p = GmmParams {
        means: tensor(&[1.0, 1.0, -1.0, 0.0], &[1, 2, 2]).repeat([n, 1, 1]),
        stds: Tensor::full([n, 2, 2], 1e-4, (Kind::Float, Device::Cpu)),
        logits: tensor(&[0.8f32.ln(), 0.2f32.ln()], &[1, 2]).repeat([n, 1]),
    };
    let x = gmm_sample(&p, &mut TorchNoise).unwrap();
    assert_eq!(x.size(), vec![n, 2]);
    let first = vecf(&x.select(1, 0));
    let share0 = first.iter().filter(|&&v| v > 0.0).count() as f64 / n as f64;
    assert!((share0 - 0.8).abs() < 0.03, "mode-0 share {share0:.3}");
    let off = first.iter().map(|v| (v.abs() - 1.0).abs()).fold(0.0f32, f32::max);
    assert!(off < 1e-3, "samples are not at the means: {off}");
}

// ------------------------------------------------------------------------------------------
// LSTM-GMM

/// Sequences whose actions are bimodal: a_t = s·(0.6, 0.6) + 0.2·o_t with s = ±1 per sequence,
/// which the observations never reveal.
fn bimodal_sequences(b: i64, t: i64) -> (Tensor, Tensor) {
    let obs = Tensor::rand([b, t, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let s = Tensor::randint(2, [b, 1, 1], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let action = s * 0.6 + &obs * 0.2;
    (obs, action)
}

fn small_lstm_cfg() -> LstmGmmConfig {
    LstmGmmConfig { horizon: 4, rnn_hidden_dim: 32, num_modes: 3, ..Default::default() }
}

#[test]
fn lstm_gmm_defaults_and_names() {
    let c = LstmGmmConfig::default();
    assert_eq!((c.horizon, c.n_obs_steps, c.n_action_steps), (10, 1, 1));
    assert_eq!((c.rnn_hidden_dim, c.rnn_num_layers, c.num_modes, c.rollout_reset_every), (400, 2, 5, 10));
    assert!(c.low_noise_eval && c.tanh_means && c.min_std == 1e-4);
    assert!(toml::from_str::<LstmGmmConfig>("num_modes = 3\nstd_activation = \"exp\"").is_ok());
    assert!(toml::from_str::<LstmGmmConfig>("nmodes = 3").is_err(), "unknown keys must be rejected");
    assert!(LstmGmmConfig { n_action_steps: 2, ..Default::default() }.validate().is_err());

    let _g = seeded(2);
    let (obs, action) = bimodal_sequences(8, 4);
    let p = LstmGmmPolicy::new(&c, 2, 2, normalizer(&obs, &action), Device::Cpu).unwrap();
    let mut names: Vec<String> = p.vs.variables().into_keys().collect();
    names.sort();
    for n in [
        "nets.policy.nets.rnn.nets.weight_ih_l0",
        "nets.policy.nets.rnn.nets.bias_hh_l1",
        "nets.policy.nets.decoder.nets.mean.weight",
        "nets.policy.nets.decoder.nets.scale.bias",
        "nets.policy.nets.decoder.nets.logits.weight",
    ] {
        assert!(names.iter().any(|k| k == n), "{n} missing from {names:?}");
    }
    // 2 LSTM layers (4·400·(in + 400) + 2·4·400 each) + heads 400→(10, 10, 5).
    let lstm = 4 * 400 * (2 + 400) + 8 * 400 + 4 * 400 * (400 + 400) + 8 * 400;
    let heads = 400 * 25 + 25;
    assert_eq!(p.num_params(), (lstm + heads) as i64);
    // Wrong normalizer dims and wrong obs shapes are errors.
    assert!(LstmGmmPolicy::new(&c, 3, 2, normalizer(&obs, &action), Device::Cpu).is_err());
    assert!(p.compute_loss(&Tensor::zeros([2, 4, 3], (Kind::Float, Device::Cpu)), &action.narrow(0, 0, 2)).is_err());
}

#[test]
fn lstm_gmm_loss_falls_and_keeps_both_modes() {
    let _g = seeded(0);
    let (obs, action) = bimodal_sequences(512, 4);
    let cfg = small_lstm_cfg();
    let p = LstmGmmPolicy::new(&cfg, 2, 2, normalizer(&obs, &action), Device::Cpu).unwrap();
    let mut opt = tch::nn::AdamW::default().build(&p.vs, 1e-2).unwrap();
    let mut losses = vec![];
    for step in 0..120 {
        let idx = Tensor::randint(512, [64], (Kind::Int64, Device::Cpu));
        let loss = p.compute_loss(&obs.index_select(0, &idx), &action.index_select(0, &idx)).unwrap();
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
        assert!(losses[step].is_finite());
    }
    let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    eprintln!("LSTM-GMM NLL {first:.3} -> {last:.3}");
    assert!(last < first - 1.0, "NLL did not fall: {first:.3} -> {last:.3}");

    // Closed-loop-style sampling from one observation window: both modes must appear.
    let window = obs.narrow(0, 0, 1).narrow(1, 0, 3).repeat([400, 1, 1]);
    let chunk = p.predict_action(&window, 0, &mut TorchNoise).unwrap();
    assert_eq!(chunk.action.size(), vec![400, 1, 2]);
    assert_eq!(chunk.action_pred.size(), vec![400, 3, 2]);
    let last_obs = window.narrow(1, 2, 1);
    let mode = (&chunk.action - last_obs * 0.2).sum_dim_intlist(-1, false, Kind::Float).flatten(0, -1);
    let pos = vecf(&mode.gt(0.0).to_kind(Kind::Float)).iter().sum::<f32>() / 400.0;
    let err = vecf(&(mode.abs() - 1.2).abs()).iter().sum::<f32>() / 400.0;
    eprintln!("LSTM-GMM mode shares: +{pos:.2}, mean |offset error| {err:.3}");
    assert!((0.15..=0.85).contains(&pos), "one mode dropped: + share {pos:.2}");
    assert!(err < 0.3, "samples are not near a mode: {err:.3}");
}

#[test]
fn lstm_gmm_rollout_state_and_windows() {
    let _g = seeded(1);
    let (obs, action) = bimodal_sequences(16, 4);
    // One mode and low-noise eval: sampling is the mean up to 1e-4 noise.
    let cfg = LstmGmmConfig { rnn_hidden_dim: 16, num_modes: 1, rollout_reset_every: 2, ..Default::default() };
    let mut p = LstmGmmPolicy::new(&cfg, 2, 2, normalizer(&obs, &action), Device::Cpu).unwrap();
    let (o1, o2) = (obs.select(1, 0).narrow(0, 0, 3), obs.select(1, 1).narrow(0, 0, 3));
    let a1 = p.act_step(&o1, &mut TorchNoise).unwrap();
    assert_eq!(a1.size(), vec![3, 2]);
    let a2 = p.act_step(&o2, &mut TorchNoise).unwrap();
    let a3 = p.act_step(&o1, &mut TorchNoise).unwrap(); // the state was zeroed after 2 steps
    let diff = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]);
    assert!(diff(&a1, &a3) < 1e-3, "reset_every=2 did not zero the state: {}", diff(&a1, &a3));

    // The stateless window call equals the stateful unroll over the same frames.
    let window = Tensor::stack(&[&o1, &o2], 1);
    let chunk = p.predict_action(&window, 0, &mut TorchNoise).unwrap();
    assert_eq!(chunk.action.size(), vec![3, 1, 2]);
    assert!(diff(&chunk.action.squeeze_dim(1), &a2) < 1e-3);

    // Without resets the third step sees the history; after reset() it starts fresh again.
    p.cfg.rollout_reset_every = 0;
    p.reset();
    let b1 = p.act_step(&o1, &mut TorchNoise).unwrap();
    let _ = p.act_step(&o2, &mut TorchNoise).unwrap();
    let b3 = p.act_step(&o1, &mut TorchNoise).unwrap();
    assert!(diff(&b1, &a1) < 1e-3);
    assert!(diff(&b1, &b3) > 1e-3, "the LSTM state had no effect");
    p.reset();
    assert!(diff(&p.act_step(&o1, &mut TorchNoise).unwrap(), &a1) < 1e-3);
    assert!(p.act_step(&Tensor::zeros([3, 5], (Kind::Float, Device::Cpu)), &mut TorchNoise).is_err());
}

// ------------------------------------------------------------------------------------------
// IBC

/// A unimodal map from the last observation frame: a_t = 0.8·o_t (To = 2, Ta = 1).
fn ibc_windows(b: i64) -> (Tensor, Tensor) {
    let obs = Tensor::rand([b, 2, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let action = &obs * 0.8;
    (obs, action)
}

fn small_ibc_cfg() -> IbcConfig {
    IbcConfig { hidden_dim: 64, dropout: 0.0, train_n_neg: 64, pred_n_samples: 512, ..Default::default() }
}

#[test]
fn ibc_defaults_and_names() {
    let c = IbcConfig::default();
    assert_eq!((c.horizon, c.n_obs_steps, c.n_action_steps), (2, 2, 1));
    assert_eq!((c.hidden_dim, c.num_hidden_layers, c.train_n_neg, c.pred_n_iter, c.pred_n_samples), (1024, 4, 1024, 5, 1024));
    assert!(c.dropout == 0.1 && c.resample_std == 3e-2 && c.positive_noise_std == 1e-4 && !c.kevin_inference);
    assert!(toml::from_str::<IbcConfig>("train_n_neg = 8").is_ok());
    assert!(toml::from_str::<IbcConfig>("n_neg = 8").is_err());
    assert!(IbcConfig { horizon: 1, ..Default::default() }.validate().is_err());

    let _g = seeded(4);
    let (obs, action) = ibc_windows(8);
    let p = IbcPolicy::new(&c, 2, 2, normalizer(&obs, &action), Device::Cpu).unwrap();
    let mut names: Vec<String> = p.vs.variables().into_keys().collect();
    names.sort();
    let want: Vec<String> = (0..5).flat_map(|i| [format!("dense{i}.bias"), format!("dense{i}.weight")]).collect();
    assert_eq!(names, want);
    let n = (6 * 1024 + 1024) + 3 * (1024 * 1024 + 1024) + (1024 + 1);
    assert_eq!(p.num_params(), n as i64);
}

#[test]
fn ibc_infonce_falls_and_dfo_finds_the_action() {
    let _g = seeded(0);
    let (obs, action) = ibc_windows(1024);
    let cfg = small_ibc_cfg();
    let mut p = IbcPolicy::new(&cfg, 2, 2, normalizer(&obs, &action), Device::Cpu).unwrap();
    let mut opt = tch::nn::AdamW::default().build(&p.vs, 1e-3).unwrap();
    let mut losses = vec![];
    for _ in 0..250 {
        let idx = Tensor::randint(1024, [64], (Kind::Int64, Device::Cpu));
        let loss = p.compute_loss(&obs.index_select(0, &idx), &action.index_select(0, &idx)).unwrap();
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    eprintln!("IBC InfoNCE {first:.3} -> {last:.3} (chance ln 65 = {:.3})", 65f64.ln());
    assert!((first - 65f64.ln()).abs() < 0.5, "initial loss {first:.3} is not near chance");
    assert!(last < first - 1.0, "InfoNCE did not fall: {first:.3} -> {last:.3}");

    // Windows longer than T_o are accepted (the first T_o frames are used).
    let test_obs = Tensor::cat(&[obs.narrow(0, 0, 64), obs.narrow(0, 0, 64).narrow(1, 0, 1)], 1);
    assert_eq!(test_obs.size(), vec![64, 3, 2]);
    let truth = action.narrow(0, 0, 64).narrow(1, 1, 1);
    let (lo, hi) = (action.amin([0, 1], false), action.amax([0, 1], false));
    for kevin in [false, true] {
        p.cfg.kevin_inference = kevin;
        let chunk = p.predict_action(&test_obs, 0, &mut TorchNoise).unwrap();
        assert_eq!(chunk.action.size(), vec![64, 1, 2]);
        let err = (&chunk.action - &truth).abs().mean(Kind::Float).double_value(&[]);
        // Andy's variant does not clamp: allow the last jitter (a few σ of 0.03 normalized).
        let slack = if kevin { 1e-5 } else { 0.15 * 0.8 };
        let below = (&lo - slack - &chunk.action).relu().max().double_value(&[]);
        let above = (&chunk.action - &hi - slack).relu().max().double_value(&[]);
        eprintln!("IBC DFO (kevin={kevin}): mean |a − a*| {err:.3}");
        assert!(below == 0.0 && above == 0.0, "out of bounds by {below} / {above}");
        assert!(err < 0.12, "DFO is not near the true action: {err:.3} (range ±0.8)");
    }
    assert!(p.predict_action(&obs.narrow(1, 0, 1), 0, &mut TorchNoise).is_err(), "T_o = 1 < n_obs_steps must fail");
}
