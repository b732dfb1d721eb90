//! diffusion_policy LinearNormalizer ('limits', [-1, 1]) semantics, key names and round trips.
use std::collections::BTreeMap;

use diffpolicy::data::normalizer::{FieldNormalizer, LinearNormalizer};
use tch::{Device, Kind, Tensor};

fn vecf(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.flatten(0, -1).to_kind(Kind::Float)).unwrap()
}

/// (N = 4, D = 3): dim 0 spans [-1, 2]; dim 1 is constant 5; dim 2 spans 5e-5 (< 1e-4).
fn data() -> Vec<f32> {
    vec![
        -1.0, 5.0, 0.30000, //
        0.0, 5.0, 0.30002, //
        1.0, 5.0, 0.30005, //
        2.0, 5.0, 0.30001,
    ]
}

#[test]
fn limits_fit_matches_dp_rule() {
    let x = data();
    let n = LinearNormalizer::fit_fields(&[("obs", &x, 3)]).unwrap();
    let f = n.field("obs").unwrap();
    let s = &f.input_stats;
    assert_eq!(s.min, vec![-1.0, 5.0, 0.30000]);
    assert_eq!(s.max, vec![2.0, 5.0, 0.30005]);
    // Mean and unbiased std, recomputed in f64.
    for d in 0..3 {
        let col: Vec<f64> = (0..4).map(|i| x[i * 3 + d] as f64).collect();
        let m = col.iter().sum::<f64>() / 4.0;
        let sd = (col.iter().map(|v| (v - m).powi(2)).sum::<f64>() / 3.0).sqrt();
        assert!((s.mean[d] as f64 - m).abs() < 1e-6, "mean[{d}]");
        assert!((s.std[d] as f64 - sd).abs() < 1e-6, "std[{d}]");
    }
    // Usual dim: scale = 2 / (max - min), offset = -1 - scale * min.
    assert_eq!(f.scale[0], 2.0f32 / 3.0f32);
    assert_eq!(f.offset[0], -1.0f32 - (2.0f32 / 3.0f32) * -1.0f32);
    // Degenerate dims (range < 1e-4): scale 1, offset = -min, so the value maps to 0.
    assert_eq!(f.scale[1], 1.0);
    assert_eq!(f.offset[1], -5.0);
    assert_eq!(f.scale[2], 1.0);
    assert_eq!(f.offset[2], -0.30000f32);

    let t = Tensor::from_slice(&x).reshape([4, 3]);
    let y = vecf(&n.normalize("obs", &t).unwrap());
    assert!((y[0] + 1.0).abs() < 1e-6 && (y[9] - 1.0).abs() < 1e-6, "min -> -1, max -> 1: {y:?}");
    for i in 0..4 {
        assert_eq!(y[i * 3 + 1], 0.0, "constant dim -> 0");
        assert!(y[i * 3 + 2].abs() < 1e-4);
    }
}

#[test]
fn normalize_round_trips_on_batches() {
    let x = data();
    let n = LinearNormalizer::fit_fields(&[("action", &x, 3)]).unwrap();
    tch::manual_seed(1);
    let a = Tensor::randn([2, 16, 3], (Kind::Float, Device::Cpu));
    let y = n.normalize("action", &a).unwrap();
    assert_eq!(y.size(), vec![2, 16, 3]);
    let back = n.unnormalize("action", &y).unwrap();
    let d = (&back - &a).abs().max().double_value(&[]);
    assert!(d < 1e-5, "round trip {d}");
    // normalize(x) = x * scale + offset, elementwise on the last dim.
    let f = n.field("action").unwrap();
    let v = a.double_value(&[1, 7, 0]);
    let want = v * f.scale[0] as f64 + f.offset[0] as f64;
    assert!((y.double_value(&[1, 7, 0]) - want).abs() < 1e-5);
    // float64 input stays float64.
    assert_eq!(n.normalize("action", &a.to_kind(Kind::Double)).unwrap().kind(), Kind::Double);
}

#[test]
fn errors_are_clear() {
    let e = LinearNormalizer::fit_fields::<&[f32]>(&[("obs", &[], 3)]).unwrap_err().to_string();
    assert!(e.contains("obs") && e.contains("no data"), "{e}");
    assert!(LinearNormalizer::fit_fields(&[("obs", &[1.0f32, 2.0][..], 3)]).is_err());
    assert!(LinearNormalizer::fit_fields(&[("obs", &[1.0f32, f32::NAN, 0.0][..], 3)]).is_err());
    let x = data();
    let n = LinearNormalizer::fit_fields(&[("obs", &x, 3)]).unwrap();
    let e = n.normalize("action", &Tensor::zeros([1, 3], (Kind::Float, Device::Cpu))).unwrap_err().to_string();
    assert!(e.contains("action") && e.contains("obs"), "{e}");
    assert!(n.normalize("obs", &Tensor::zeros([1, 4], (Kind::Float, Device::Cpu))).is_err());
}

#[test]
fn named_tensors_use_dp_keys_and_round_trip() {
    let x = data();
    let act = vec![0.0f32, 1.0, 2.0, 3.0];
    let n = LinearNormalizer::fit_fields(&[("obs", &x[..], 3), ("action", &act[..], 2)]).unwrap();
    let named = n.to_named_tensors();
    let keys: Vec<&str> = named.iter().map(|(k, _)| k.as_str()).collect();
    for field in ["obs", "action"] {
        for key in ["scale", "offset", "input_stats.min", "input_stats.max", "input_stats.mean", "input_stats.std"] {
            let k = format!("normalizer.params_dict.{field}.{key}");
            assert!(keys.contains(&k.as_str()), "missing {k}");
        }
    }
    assert_eq!(named.len(), 12);
    for (k, t) in &named {
        assert_eq!(t.kind(), Kind::Float, "{k}");
        assert_eq!(t.dim(), 1, "{k}");
    }
    // A whole state dict may be passed; other keys are ignored.
    let mut sd: BTreeMap<String, Tensor> = named.into_iter().collect();
    sd.insert("model.weight".into(), Tensor::zeros([2, 2], (Kind::Float, Device::Cpu)));
    let back = LinearNormalizer::from_named_tensors(&sd).unwrap();
    assert_eq!(back, n);
    // A missing tensor is an error naming it.
    sd.remove("normalizer.params_dict.action.offset");
    let e = LinearNormalizer::from_named_tensors(&sd).unwrap_err().to_string();
    assert!(e.contains("normalizer.params_dict.action.offset"), "{e}");

    // serde round trip.
    let json = serde_json::to_string(&n).unwrap();
    let from_json: LinearNormalizer = serde_json::from_str(&json).unwrap();
    assert_eq!(from_json, n);
}

#[test]
fn image_range_and_single_row() {
    let mut n = LinearNormalizer::new();
    n.insert("image", FieldNormalizer::image_range());
    let img = Tensor::full([1, 3, 4, 4], 0.25, (Kind::Float, Device::Cpu));
    let y = n.normalize("image", &img).unwrap();
    assert!((y.double_value(&[0, 2, 3, 3]) + 0.5).abs() < 1e-7);
    // One row: every dim is degenerate; std is 0 (not NaN) so the stats stay serializable.
    let one = LinearNormalizer::fit_fields(&[("obs", &[1.0f32, 2.0][..], 2)]).unwrap();
    let f = one.field("obs").unwrap();
    assert_eq!(f.scale, vec![1.0, 1.0]);
    assert_eq!(f.offset, vec![-1.0, -2.0]);
    assert_eq!(f.input_stats.std, vec![0.0, 0.0]);
}

#[test]
fn doc_example_of_fit_fields() {
    // Mirrors the doctest on `LinearNormalizer::fit_fields`.
    let obs = vec![0.0f32, 5.0, 2.0, 5.0];
    let n = LinearNormalizer::fit_fields(&[("obs", &obs, 2)]).unwrap();
    let x = Tensor::from_slice(&obs).reshape([1, 2, 2]);
    let y = n.normalize("obs", &x).unwrap();
    assert_eq!(y.size(), vec![1, 2, 2]);
    assert_eq!(vecf(&y), vec![-1.0, 0.0, 1.0, 0.0]);
}
