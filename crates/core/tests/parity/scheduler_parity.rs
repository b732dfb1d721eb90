//! Replays the diffusers 0.27.2 scheduler loops stored in `schedulers.safetensors`: every case
//! listed in `schedulers.json`, built from its own diffusers config, run with the closed-form
//! fake model and the recorded noise, must reproduce the visited timesteps and `NAME.final`
//! (1e-4); `betas`, `alphas_cumprod` and `add_noise.*` are checked too.
use std::collections::HashMap;

use diffpolicy::diffusion::{FromDiffusers, 
    NoiseSource, PredictionType, ReplayNoise, SamplerKind, Scheduler, SchedulerConfig, TorchNoise,
};
use diffpolicy::fixtures::{check_close, fixture, tol};
use tch::{Device, Kind, Tensor};

type Fixture = HashMap<String, Tensor>;

fn load() -> (serde_json::Value, Fixture) {
    let json_path = fixture("schedulers.json").expect("schedulers.json fixture");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json_path).expect("read schedulers.json")).expect("parse json");
    let st = Tensor::read_safetensors(fixture("schedulers.safetensors").expect("schedulers.safetensors fixture"))
        .expect("read safetensors");
    (json, st.into_iter().collect())
}

fn get<'a>(f: &'a Fixture, k: &str) -> &'a Tensor {
    f.get(k).unwrap_or_else(|| panic!("fixture lacks `{k}`"))
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shape mismatch");
    (a.to_kind(Kind::Double) - b.to_kind(Kind::Double)).abs().max().double_value(&[])
}

fn f32s(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.flatten(0, -1).to_kind(Kind::Float)).expect("to vec")
}

/// The fake model of the JSON: `eps_or_x0 = tanh(0.5*x) * (t+1)/num_train_timesteps + 0.1*sin(x)`.
fn fake_model(json: &serde_json::Value, n_train: usize) -> impl FnMut(&Tensor, i64) -> anyhow::Result<Tensor> {
    let expr = json["fake_model"].as_str().expect("fake_model string");
    assert_eq!(
        expr.replace(' ', ""),
        "eps_or_x0=tanh(0.5*x)*(t+1)/num_train_timesteps+0.1*sin(x)",
        "the fixture's fake model changed; update this test"
    );
    move |x: &Tensor, t: i64| Ok((x * 0.5).tanh() * ((t + 1) as f64) / (n_train as f64) + x.sin() * 0.1)
}

fn case_config(case: &serde_json::Value) -> SchedulerConfig {
    let sampler = match case["scheduler"].as_str().expect("scheduler") {
        "ddpm" => SamplerKind::Ddpm,
        "ddim" => SamplerKind::Ddim,
        other => panic!("unknown scheduler {other}"),
    };
    let n = case["num_inference_steps"].as_u64().expect("num_inference_steps") as usize;
    let cfg = SchedulerConfig::from_diffusers(&case["config"], sampler, Some(n)).expect("map diffusers config");
    let pt: PredictionType = serde_json::from_value(case["prediction_type"].clone()).expect("prediction_type");
    assert_eq!(cfg.prediction_type, pt, "case prediction_type disagrees with its config");
    cfg
}

#[test]
fn betas_and_alphas_cumprod_match() {
    let (json, f) = load();
    let cfg = case_config(&json["cases"][0]);
    let s = Scheduler::new(&cfg).expect("scheduler");
    let betas = f32s(get(&f, "betas"));
    let ac = f32s(get(&f, "alphas_cumprod"));
    assert_eq!(betas.len(), s.betas().len());
    for (i, (a, b)) in s.betas().iter().zip(&betas).enumerate() {
        assert!((a - b).abs() <= 1e-7 + 1e-6 * b.abs(), "beta[{i}]: {a} vs {b}");
    }
    for (i, (a, b)) in s.alphas_cumprod().iter().zip(&ac).enumerate() {
        assert!((a - b).abs() <= 1e-6 * b.abs() + 1e-12, "alphas_cumprod[{i}]: {a} vs {b}");
    }
    let exact_b = s.betas().iter().zip(&betas).filter(|(a, b)| a == b).count();
    let exact_ac = s.alphas_cumprod().iter().zip(&ac).filter(|(a, b)| a == b).count();
    println!("betas bit-exact {exact_b}/{}, alphas_cumprod bit-exact {exact_ac}/{}", betas.len(), ac.len());
}

#[test]
fn add_noise_matches() {
    let (json, f) = load();
    let s = Scheduler::new(&case_config(&json["cases"][0])).expect("scheduler");
    let xt = s
        .f_add_noise(get(&f, "add_noise.x0"), get(&f, "add_noise.eps"), get(&f, "add_noise.t"))
        .expect("add_noise");
    check_close("add_noise vs diffusers", &xt, get(&f, "add_noise.xt"), tol::FORWARD).unwrap();
}

#[test]
fn every_case_replays() {
    let (json, f) = load();
    let cases = json["cases"].as_array().expect("cases");
    assert!(!cases.is_empty());
    for case in cases {
        let name = case["name"].as_str().expect("name");
        let cfg = case_config(case);
        let s = Scheduler::new(&cfg).expect("scheduler");
        let n = cfg.default_inference_steps();

        let ts: Vec<i64> = Vec::<i64>::try_from(get(&f, &format!("{name}.timesteps"))).expect("timesteps");
        assert_eq!(s.timesteps(n), ts, "{name}: visited timesteps");

        let mut noise = ReplayNoise::from_stacked(get(&f, &format!("{name}.noise"))).expect("noise");
        let recorded = noise.remaining();
        let mut model = fake_model(&json, cfg.num_train_timesteps);
        let x0 = s
            .sample(get(&f, &format!("{name}.init")).detach_copy(), n, &mut model, &mut noise)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        // DDPM draws once per step with t > 0; DDIM with eta = 0 never draws.
        let expected_draws = match cfg.sampler {
            SamplerKind::Ddpm => ts.iter().filter(|&&t| t > 0).count(),
            SamplerKind::Ddim => 0,
        };
        println!("{name}: {} steps, noise used {}/{recorded}", ts.len(), noise.consumed());
        check_close(&format!("{name}: final vs diffusers"), &x0, get(&f, &format!("{name}.final")), tol::SAMPLER).unwrap();
        assert_eq!(noise.consumed(), expected_draws, "{name}: noise draws");
    }
}

#[test]
fn step_by_step_equals_sample() {
    // `sample` is the loop of `step`; also checks that `training_target` picks per prediction type.
    let (json, f) = load();
    let case = &json["cases"][1];
    let name = case["name"].as_str().expect("name");
    let cfg = case_config(case);
    let s = Scheduler::new(&cfg).expect("scheduler");
    let n = cfg.default_inference_steps();
    let mut noise = ReplayNoise::from_stacked(get(&f, &format!("{name}.noise"))).expect("noise");
    let mut model = fake_model(&json, cfg.num_train_timesteps);
    let mut x = get(&f, &format!("{name}.init")).detach_copy();
    for t in s.timesteps(n) {
        let out = model(&x, t).expect("model");
        x = s.step(&out, t, &x, n, &mut noise);
    }
    check_close(&format!("{name}: step by step vs diffusers"), &x, get(&f, &format!("{name}.final")), tol::SAMPLER).unwrap();

    let a = Tensor::ones([2], (Kind::Float, Device::Cpu));
    let b = Tensor::zeros([2], (Kind::Float, Device::Cpu));
    let eps = Scheduler::new(&SchedulerConfig { prediction_type: PredictionType::Epsilon, ..Default::default() }).unwrap();
    let smp = Scheduler::new(&SchedulerConfig { prediction_type: PredictionType::Sample, ..Default::default() }).unwrap();
    assert_eq!(eps.training_target(&a, &b).sum(Kind::Float).double_value(&[]), 0.0);
    assert_eq!(smp.training_target(&a, &b).sum(Kind::Float).double_value(&[]), 2.0);
}

/// A noise source that counts its draws and returns ones, so the stochastic term is visible.
struct Ones(usize);
impl NoiseSource for Ones {
    fn randn(&mut self, shape: &[i64], kind: Kind, device: Device) -> Result<Tensor, diffpolicy::diffusion::DiffusionError> {
        self.0 += 1;
        Ok(Tensor::ones(shape, (kind, device)))
    }
}

#[test]
fn ddim_eta_positive_variance_and_noise() {
    let (json, _f) = load();
    // A DDIM case of the fixture, with eta = 0.7.
    let case = json["cases"].as_array().unwrap().iter().find(|c| c["scheduler"] == "ddim").expect("a ddim case");
    let mut cfg = case_config(case);
    cfg.eta = 0.7;
    cfg.clip_sample = false;
    let s = Scheduler::new(&cfg).expect("scheduler");
    let n = cfg.default_inference_steps();
    let ac = s.alphas_cumprod().to_vec();
    let ts = s.timesteps(n);
    let ratio = (cfg.num_train_timesteps / n) as i64;

    for &t in &ts {
        // The variance formula, recomputed directly in f64.
        let a_t = ac[t as usize] as f64;
        let prev = t - ratio;
        let a_prev = if prev >= 0 { ac[prev as usize] as f64 } else { s.final_alpha_cumprod() as f64 };
        let direct = (1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev);
        let v = s.f_variance(t, n).expect("variance") as f64;
        assert!((v - direct).abs() <= 1e-5 * direct.abs() + 1e-9, "t={t}: variance {v} vs {direct}");

        // One step with a constant model output, against the closed form of eq. 12.
        let x = Tensor::full([2, 3], 0.3, (Kind::Float, Device::Cpu));
        let eps = Tensor::full([2, 3], -0.2, (Kind::Float, Device::Cpu));
        let mut ones = Ones(0);
        let y = s.step(&eps, t, &x, n, &mut ones);
        assert_eq!(ones.0, 1, "t={t}: eta > 0 must draw noise once per step");
        let sigma = 0.7 * direct.sqrt();
        let x0 = (0.3 - (1.0 - a_t).sqrt() * -0.2) / a_t.sqrt();
        let want = a_prev.sqrt() * x0 + (1.0 - a_prev - sigma * sigma).max(0.0).sqrt() * -0.2 + sigma * 1.0;
        let got = y.double_value(&[0, 0]);
        assert!((got - want).abs() <= 1e-4 * want.abs().max(1.0), "t={t}: step {got} vs {want}");
    }

    // The same step with eta = 0 draws nothing and differs.
    let cfg0 = SchedulerConfig { eta: 0.0, ..cfg.clone() };
    let s0 = Scheduler::new(&cfg0).unwrap();
    let x = Tensor::full([2, 3], 0.3, (Kind::Float, Device::Cpu));
    let eps = Tensor::full([2, 3], -0.2, (Kind::Float, Device::Cpu));
    let mut ones = Ones(0);
    let y0 = s0.step(&eps, ts[0], &x, n, &mut ones);
    assert_eq!(ones.0, 0);
    let y1 = s.step(&eps, ts[0], &x, n, &mut Ones(0));
    assert!(max_abs_diff(&y0, &y1) > 1e-3);

    // With real noise, a full eta = 1 loop consumes one draw per step.
    tch::manual_seed(0);
    let cfg1 = SchedulerConfig { eta: 1.0, ..cfg };
    let s1 = Scheduler::new(&cfg1).unwrap();
    let mut recorded = Vec::new();
    for _ in 0..n {
        recorded.push(Tensor::randn([3, 16, 2], (Kind::Float, Device::Cpu)));
    }
    let mut replay = ReplayNoise::new(recorded);
    let mut model = fake_model(&json, cfg1.num_train_timesteps);
    let x_t = TorchNoise.randn(&[3, 16, 2], Kind::Float, Device::Cpu).unwrap();
    let out = s1.sample(x_t, n, &mut model, &mut replay).unwrap();
    assert_eq!(replay.consumed(), n);
    assert!(out.isfinite().all().int64_value(&[]) == 1);
    // Exhausted replay is an error, not a panic.
    let err = s1.f_step(&out, ts[0], &out, n, &mut replay).unwrap_err();
    assert!(err.to_string().contains("exhausted"), "{err}");
}

#[test]
fn config_validation_names_fields() {
    let too_many = SchedulerConfig { num_inference_steps: Some(101), ..Default::default() };
    let e = Scheduler::new(&too_many).unwrap_err().to_string();
    assert!(e.contains("num_inference_steps"), "{e}");
    let offset = SchedulerConfig { num_inference_steps: Some(100), steps_offset: 1, ..Default::default() };
    assert!(Scheduler::new(&offset).unwrap_err().to_string().contains("num_inference_steps"));
    let eta = SchedulerConfig { eta: 0.5, ..Default::default() };
    assert!(Scheduler::new(&eta).unwrap_err().to_string().contains("eta"));
    let s = Scheduler::new(&SchedulerConfig::default()).unwrap();
    assert!(s.f_timesteps(0).is_err());
    assert_eq!(s.timesteps(8), vec![84, 72, 60, 48, 36, 24, 12, 0]);
    let x = Tensor::zeros([2, 4], (Kind::Float, Device::Cpu));
    assert!(s.f_add_noise(&x, &x, &Tensor::from_slice(&[0i64, 100])).is_err());
    assert!(s.f_step(&x, 100, &x, 100, &mut TorchNoise).is_err());

    // serde: names and unknown fields.
    let toml_cfg: SchedulerConfig =
        serde_json::from_str(r#"{"sampler":"ddim","beta_schedule":"linear","prediction_type":"sample","num_inference_steps":8}"#)
            .unwrap();
    assert_eq!(toml_cfg.sampler, SamplerKind::Ddim);
    assert!(serde_json::from_str::<SchedulerConfig>(r#"{"variance_type":"fixed_small"}"#).is_err());
    // Unsupported diffusers settings are refused, naming the key.
    let bad = serde_json::json!({"thresholding": true});
    assert!(SchedulerConfig::from_diffusers(&bad, SamplerKind::Ddpm, None).unwrap_err().to_string().contains("thresholding"));
}

#[test]
fn linear_schedule_matches_linspace() {
    let cfg = SchedulerConfig { beta_schedule: diffpolicy::diffusion::BetaSchedule::Linear, ..Default::default() };
    let s = Scheduler::new(&cfg).unwrap();
    let want = f32s(&Tensor::linspace(1e-4, 0.02, 100, (Kind::Float, Device::Cpu)));
    assert_eq!(s.betas(), &want[..]);
    let ac = f32s(&(Tensor::from_slice(&want).neg() + 1.0).cumprod(0, Kind::Float));
    assert_eq!(s.alphas_cumprod(), &ac[..]);
}

#[test]
fn doc_example_and_toml_round_trip() {
    // Mirrors the doctest on `Scheduler::add_noise`.
    let s = Scheduler::new(&SchedulerConfig::default()).unwrap();
    let x0 = Tensor::ones([4, 16, 2], (Kind::Float, Device::Cpu));
    let eps = Tensor::zeros([4, 16, 2], (Kind::Float, Device::Cpu));
    let t = Tensor::from_slice(&[0i64, 10, 50, 99]);
    let xt = s.add_noise(&x0, &eps, &t);
    assert_eq!(xt.size(), vec![4, 16, 2]);
    // With eps = 0, x_t = sqrt(alpha_bar_t) per batch row.
    let want = s.alphas_cumprod()[50].sqrt() as f64;
    assert!((xt.double_value(&[2, 7, 1]) - want).abs() < 1e-7);
    // The config survives TOML (the run config's format), with and without the Option.
    for cfg in [SchedulerConfig::default(), SchedulerConfig { num_inference_steps: Some(8), sampler: SamplerKind::Ddim, eta: 0.5, ..Default::default() }] {
        let text = toml::to_string(&cfg).unwrap();
        let back: SchedulerConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg, "{text}");
    }
}
