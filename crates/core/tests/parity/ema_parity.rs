//! EMA decay against diffusion_policy's `EMAModel.get_decay` (ema.safetensors, 1e-6), and the
//! update rule on a real `VarStore`.
use std::collections::BTreeMap;

use diffpolicy::fixtures::{check_close, fixture, tol};
use diffpolicy::nn::ema::{Ema, EmaConfig};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// The EmaConfig named by the fixture's `rule`, e.g.
/// `diffusion_policy EMAModel(update_after_step=0, inv_gamma=1, power=0.75, min=0, max=0.9999).get_decay(step)`.
fn config_from_rule(rule: &str) -> EmaConfig {
    let inner = rule.split_once('(').and_then(|(_, r)| r.split_once(')')).map(|(a, _)| a).expect("rule has (...)");
    let mut cfg = EmaConfig::default();
    let mut seen = 0;
    for kv in inner.split(',') {
        let (k, v) = kv.split_once('=').expect("key=value");
        let v: f64 = v.trim().parse().expect("number");
        match k.trim() {
            "update_after_step" => cfg.update_after_step = v as u64,
            "inv_gamma" => cfg.inv_gamma = v,
            "power" => cfg.power = v,
            "min" | "min_value" => cfg.min_value = v,
            "max" | "max_value" => cfg.max_value = v,
            other => panic!("unknown EMA parameter `{other}` in the fixture rule"),
        }
        seen += 1;
    }
    assert_eq!(seen, 5, "the rule should name all five parameters");
    cfg
}

fn fixture_config_and_values() -> (EmaConfig, Vec<i64>, Vec<f32>) {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("ema.json").expect("ema.json")).expect("read")).expect("json");
    let cfg = config_from_rule(json["rule"].as_str().expect("rule"));
    let st: BTreeMap<String, Tensor> =
        Tensor::read_safetensors(fixture("ema.safetensors").expect("ema.safetensors")).expect("read").into_iter().collect();
    let steps = Vec::<i64>::try_from(&st["steps"]).expect("steps");
    let decay = Vec::<f32>::try_from(&st["decay"]).expect("decay");
    assert_eq!(steps.len(), decay.len());
    (cfg, steps, decay)
}

#[test]
fn decay_matches_fixture() {
    let (cfg, steps, decay) = fixture_config_and_values();
    assert_eq!(cfg, EmaConfig::default(), "fixture uses diffusion_policy's defaults");
    let mut worst = 0.0f64;
    for (s, d) in steps.iter().zip(&decay) {
        let ours = cfg.decay_at(*s as u64);
        let diff = (ours - *d as f64).abs();
        worst = worst.max(diff);
        assert!(diff <= 1e-6, "step {s}: decay {ours} vs {d}");
    }
    println!("{} steps, max abs diff {worst:e}", steps.len());
    // The rule's edge cases: the first two steps copy, then 1 - 2^-0.75, capped at max_value.
    assert_eq!(cfg.decay_at(0), 0.0);
    assert_eq!(cfg.decay_at(1), 0.0);
    assert!((cfg.decay_at(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-15);
    assert_eq!(cfg.decay_at(10_000_000), 0.9999);
    let delayed = EmaConfig { update_after_step: 5, ..cfg.clone() };
    assert_eq!(delayed.decay_at(6), 0.0);
    assert!(delayed.decay_at(7) > 0.0);
}

fn store() -> VarStore {
    let vs = VarStore::new(Device::Cpu);
    let root = vs.root();
    let _w = root.sub("model").randn("weight", &[3, 2], 0.0, 1.0);
    let _b = root.sub("model").zeros("bias", &[3]);
    let _rm = root.sub("model").zeros_no_train("running_mean", &[3]);
    vs
}

fn get(vs: &VarStore, name: &str) -> Tensor {
    vs.variables()[name].shallow_clone()
}

fn set(vs: &VarStore, name: &str, value: &Tensor) {
    let mut v = get(vs, name);
    tch::no_grad(|| v.copy_(value));
}

#[test]
fn update_averages_trainable_and_copies_buffers() {
    let (cfg, _, _) = fixture_config_and_values();
    tch::manual_seed(3);
    let vs = store();
    let mut ema = Ema::new(&vs, cfg.clone()).expect("ema");
    assert_eq!(ema.is_averaged("model.weight"), Some(true));
    assert_eq!(ema.is_averaged("model.running_mean"), Some(false));
    assert_eq!(ema.is_averaged("nope"), None);

    // Reference: the same recursion in f64 on CPU.
    let mut ref_w = get(&vs, "model.weight").to_kind(Kind::Double);
    let mut ref_b = get(&vs, "model.bias").to_kind(Kind::Double);
    for k in 0..12u64 {
        // "Training" moves the parameters and the buffer.
        let w = Tensor::randn([3, 2], (Kind::Float, Device::Cpu));
        let b = Tensor::randn([3], (Kind::Float, Device::Cpu));
        let rm = Tensor::full([3], k as f64, (Kind::Float, Device::Cpu));
        set(&vs, "model.weight", &w);
        set(&vs, "model.bias", &b);
        set(&vs, "model.running_mean", &rm);
        let d = cfg.decay_at(k);
        assert_eq!(ema.next_decay(), d);
        ema.update(&vs).expect("update");
        assert_eq!(ema.last_decay(), d);
        ref_w = &ref_w * d + w.to_kind(Kind::Double) * (1.0 - d);
        ref_b = &ref_b * d + b.to_kind(Kind::Double) * (1.0 - d);
        let named: BTreeMap<String, Tensor> = ema.named_tensors().into_iter().collect();
        for (name, want) in [("model.weight", &ref_w), ("model.bias", &ref_b)] {
            check_close(&format!("step {k}: EMA {name} vs f64"), &named[name].to_kind(Kind::Double), want, tol::ELEMENTWISE).unwrap();
        }
        assert_eq!(named["model.running_mean"].double_value(&[0]), k as f64, "buffers are copied");
        if k < 2 {
            // decay 0: the EMA equals the parameters.
            assert_eq!((&named["model.weight"] - &w).abs().max().double_value(&[]), 0.0);
        }
    }
    assert_eq!(ema.num_updates(), 12);
    // After several updates the EMA lags the parameters.
    let named: BTreeMap<String, Tensor> = ema.named_tensors().into_iter().collect();
    assert!((&named["model.weight"] - get(&vs, "model.weight")).abs().max().double_value(&[]) > 1e-3);
    // The EMA does not track gradients.
    assert!(!named["model.weight"].requires_grad());
}

#[test]
fn copy_to_and_resume() {
    tch::manual_seed(5);
    let vs = store();
    let mut ema = Ema::new(&vs, EmaConfig::default()).expect("ema");
    for _ in 0..5 {
        set(&vs, "model.weight", &Tensor::randn([3, 2], (Kind::Float, Device::Cpu)));
        ema.update(&vs).expect("update");
    }
    // copy_to writes the shadow weights.
    let mut other = store();
    ema.copy_to(&mut other).expect("copy_to");
    let named: BTreeMap<String, Tensor> = ema.named_tensors().into_iter().collect();
    assert_eq!((get(&other, "model.weight") - &named["model.weight"]).abs().max().double_value(&[]), 0.0);

    // Checkpoint round trip: a fresh EMA restored from the named tensors continues identically.
    let saved: BTreeMap<String, Tensor> = ema.named_tensors().into_iter().map(|(k, t)| (k, t.detach_copy())).collect();
    let mut resumed = Ema::new(&store(), EmaConfig::default()).expect("ema");
    resumed.load_named(&saved, ema.num_updates()).expect("load_named");
    assert_eq!(resumed.num_updates(), 5);
    assert_eq!(resumed.last_decay(), ema.last_decay());
    set(&vs, "model.weight", &Tensor::randn([3, 2], (Kind::Float, Device::Cpu)));
    ema.update(&vs).unwrap();
    resumed.update(&vs).unwrap();
    let a: BTreeMap<String, Tensor> = ema.named_tensors().into_iter().collect();
    let b: BTreeMap<String, Tensor> = resumed.named_tensors().into_iter().collect();
    for k in a.keys() {
        assert_eq!((&a[k] - &b[k]).abs().max().double_value(&[]), 0.0, "{k}");
    }

    // Mismatches are errors that say what is wrong.
    let mut partial: BTreeMap<String, Tensor> = saved.iter().map(|(k, t)| (k.clone(), t.shallow_clone())).collect();
    partial.remove("model.bias");
    let e = resumed.load_named(&partial, 1).unwrap_err().to_string();
    assert!(e.contains("model.bias"), "{e}");
    let small = VarStore::new(Device::Cpu);
    let _ = small.root().sub("model").zeros("weight", &[3, 2]);
    let e = resumed.update(&small).unwrap_err().to_string();
    assert!(e.contains("model.bias"), "{e}");
}

#[test]
fn config_serde() {
    let cfg: EmaConfig = toml::from_str("power = 0.5").expect("toml");
    assert_eq!(cfg, EmaConfig { power: 0.5, ..EmaConfig::default() });
    assert!(toml::from_str::<EmaConfig>("decay = 0.5").is_err());
    assert!(Ema::new(&store(), EmaConfig { max_value: 1.5, ..EmaConfig::default() }).is_err());
}
