//! Wire messages ⇄ tensors, with the checks that keep a bad request from reaching the network.
//!
//! Every error is an INVALID_ARGUMENT status whose message starts with the field's path, e.g.
//! `observation.features["observation.state"]: expected shape [2], got [3]`.
use std::collections::BTreeMap;

use diffpolicy_interop::{FeatureDtype, FeatureSpec, PolicySpec};
use tch::Tensor;
use tonic::Status;

use crate::proto::{value, DType, Image, Observation, Tensor as WireTensor, Value};

/// The values of one feature at one step, checked against its spec: images as float CHW in
/// [0, 1], vectors as float.
pub fn observation_to_tensors(obs: &Observation, spec: &PolicySpec, field: &str) -> Result<BTreeMap<String, Tensor>, Status> {
    let known = || spec.features.iter().map(|f| format!("`{}`", f.key)).collect::<Vec<_>>().join(", ");
    if let Some(k) = obs.features.keys().find(|k| !spec.features.iter().any(|f| &f.key == *k)) {
        return Err(Status::invalid_argument(format!("{field}.features[\"{k}\"]: unknown feature; the policy reads {}", known())));
    }
    let mut out = BTreeMap::new();
    for f in &spec.features {
        let path = format!("{field}.features[\"{}\"]", f.key);
        let v = obs
            .features
            .get(&f.key)
            .ok_or_else(|| Status::invalid_argument(format!("{path}: missing; the policy reads {}", known())))?;
        let values = value_to_f32(v, f, &path)?;
        let t = Tensor::from_slice(&values).reshape(f.shape.as_slice());
        out.insert(f.key.clone(), t);
    }
    Ok(out)
}

/// A window of observations (oldest first), stacked per feature to (T_o, …).
pub fn window_to_tensors(window: &[Observation], spec: &PolicySpec, field: &str) -> Result<BTreeMap<String, Tensor>, Status> {
    if window.len() != spec.n_obs_steps {
        return Err(Status::invalid_argument(format!(
            "{field}: expected n_obs_steps = {} observations (oldest first), got {}",
            spec.n_obs_steps,
            window.len()
        )));
    }
    let steps =
        window.iter().enumerate().map(|(i, o)| observation_to_tensors(o, spec, &format!("{field}[{i}]"))).collect::<Result<Vec<_>, _>>()?;
    Ok(stack_steps(&steps.iter().collect::<Vec<_>>()))
}

/// Stacks per-step tensors to (T, …) per key.
pub fn stack_steps(steps: &[&BTreeMap<String, Tensor>]) -> BTreeMap<String, Tensor> {
    let mut out = BTreeMap::new();
    if let Some(first) = steps.first() {
        for k in first.keys() {
            let ts: Vec<&Tensor> = steps.iter().filter_map(|s| s.get(k)).collect();
            out.insert(k.clone(), Tensor::stack(&ts, 0));
        }
    }
    out
}

fn value_to_f32(v: &Value, f: &FeatureSpec, path: &str) -> Result<Vec<f32>, Status> {
    let bad = |msg: String| Status::invalid_argument(format!("{path}: {msg}"));
    match &v.kind {
        None => Err(bad("no value (set `tensor` or `image`)".into())),
        Some(value::Kind::Tensor(t)) => tensor_to_f32(t, f, path),
        Some(value::Kind::Image(img)) => {
            if f.dtype != FeatureDtype::Image {
                return Err(bad(format!("an image was sent for a {} feature of shape {:?}; send a float32 tensor", f.dtype.name(), f.shape)));
            }
            image_to_chw(img, &f.shape, path)
        }
    }
}

/// A wire tensor as f32, checked: dtype, shape, byte length, finite values (and [0, 1] for
/// float images; uint8 images are scaled by 1/255).
fn tensor_to_f32(t: &WireTensor, f: &FeatureSpec, path: &str) -> Result<Vec<f32>, Status> {
    let bad = |msg: String| Status::invalid_argument(format!("{path}: {msg}"));
    let dtype = DType::try_from(t.dtype).map_err(|_| bad(format!("unknown dtype {}", t.dtype)))?;
    if t.shape != f.shape {
        return Err(bad(format!("expected shape {:?}, got {:?}", f.shape, t.shape)));
    }
    let n: usize = f.shape.iter().map(|&d| d as usize).product();
    let width = match dtype {
        DType::DtypeFloat32 => 4,
        DType::DtypeFloat64 => 8,
        DType::DtypeUint8 => 1,
    };
    if t.data.len() != n * width {
        return Err(bad(format!("{} bytes of data for {n} {} values; expected {}", t.data.len(), dtype.as_str_name(), n * width)));
    }
    let values: Vec<f32> = match dtype {
        DType::DtypeFloat32 => t.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        DType::DtypeFloat64 => t.data.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f32).collect(),
        DType::DtypeUint8 => {
            if f.dtype != FeatureDtype::Image {
                return Err(bad("uint8 is for images; send float32 or float64".into()));
            }
            return Ok(t.data.iter().map(|&b| f32::from(b) / 255.0).collect());
        }
    };
    if let Some((i, x)) = values.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        return Err(bad(format!("element {i} is {x} (values must be finite)")));
    }
    if f.dtype == FeatureDtype::Image {
        if let Some((i, x)) = values.iter().enumerate().find(|(_, x)| !(0.0..=1.0).contains(*x)) {
            return Err(bad(format!("element {i} is {x}: float images must lie in [0, 1]")));
        }
    }
    Ok(values)
}

/// An HWC uint8 image (raw or JPEG) as float CHW in [0, 1], checked against (C, H, W).
fn image_to_chw(img: &Image, shape: &[i64], path: &str) -> Result<Vec<f32>, Status> {
    let bad = |msg: String| Status::invalid_argument(format!("{path}: {msg}"));
    let [c, h, w] = [shape[0] as usize, shape[1] as usize, shape[2] as usize];
    let (hwc, got_h, got_w, got_c) = if !img.jpeg.is_empty() {
        if !img.data.is_empty() {
            return Err(bad("both `data` and `jpeg` are set; send one".into()));
        }
        let decoded = image::load_from_memory_with_format(&img.jpeg, image::ImageFormat::Jpeg).map_err(|e| bad(format!("jpeg: {e}")))?;
        let (gw, gh) = (decoded.width() as usize, decoded.height() as usize);
        let bytes = if c == 1 { decoded.into_luma8().into_raw() } else { decoded.into_rgb8().into_raw() };
        for (name, declared, got) in [("height", img.height as usize, gh), ("width", img.width as usize, gw)] {
            if declared != 0 && declared != got {
                return Err(bad(format!("jpeg: `{name}` says {declared} but the image has {got}")));
            }
        }
        (bytes, gh, gw, c)
    } else {
        let (gh, gw, gc) = (img.height as usize, img.width as usize, img.channels as usize);
        if img.data.len() != gh * gw * gc {
            return Err(bad(format!("{} bytes of data for a {gh}x{gw}x{gc} (HWC) image; expected {}", img.data.len(), gh * gw * gc)));
        }
        (img.data.to_vec(), gh, gw, gc)
    };
    if (got_h, got_w, got_c) != (h, w, c) {
        return Err(bad(format!("expected a {h}x{w}x{c} (HWC) image, got {got_h}x{got_w}x{got_c}")));
    }
    let mut chw = vec![0f32; c * h * w];
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                chw[(ch * h + y) * w + x] = f32::from(hwc[(y * w + x) * c + ch]) / 255.0;
            }
        }
    }
    Ok(chw)
}

/// A request's initial noise x_T, checked: (horizon, Da), float, finite.
pub fn noise_to_f32(t: &WireTensor, spec: &PolicySpec, path: &str) -> Result<Vec<f32>, Status> {
    let f = FeatureSpec { key: path.into(), shape: vec![spec.horizon as i64, spec.action_dim], dtype: FeatureDtype::Float32 };
    tensor_to_f32(t, &f, path)
}

/// A float tensor for the wire.
pub fn f32_tensor(values: &[f32], shape: &[i64]) -> WireTensor {
    WireTensor { shape: shape.to_vec(), dtype: DType::DtypeFloat32 as i32, data: values.iter().flat_map(|x| x.to_le_bytes()).collect() }
}
