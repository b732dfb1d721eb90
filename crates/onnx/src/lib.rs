//! Export of diffpolicy's noise-prediction network as ONNX, for users who run TensorRT,
//! onnxruntime or tract on their own hardware.
//!
//! [`export`] reads a training checkpoint (the runtime's [`Checkpoint`]: the EMA weights when the
//! run kept them) and writes two files into a new folder:
//! - `model.onnx`: the `ConditionalUnet1D` ([`unet1d`]), opset 17, the reference's parameter names
//!   as initializer names, the batch and horizon as free dimensions; for a visuomotor policy with
//!   its image encoder in front ([`rgb_encoder`]), taking the frames and the state; or the
//!   `TransformerForDiffusion` ([`transformer`], free batch);
//! - `policy.json` ([`sidecar`]): what the graph does not hold — the windows (T_o, T, T_e), the
//!   normalizer's affine maps, the scheduler (its config, ᾱ_t and the default timesteps) or the
//!   consistency student's settings, and the run's `[policy]` table — so that a user can
//!   write the sampling loop around the graph.
//!
//! What it cannot write (point clouds, the EDM teacher, IBC, LSTM-GMM) is refused by name,
//! as the runtime refuses it; every weight of the network must land in the graph.
use std::path::{Path, PathBuf};

use prost::Message;

use diffpolicy_runtime::checkpoint::Checkpoint;

pub mod graph;
pub mod rgb_encoder;
pub mod sidecar;
pub mod tract;
pub mod transformer;
pub mod unet1d;

/// ONNX's protobuf types (`proto/onnx.proto`).
#[allow(clippy::all, missing_docs)]
pub mod proto {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

/// The opset the graphs are written for.
pub const OPSET: i64 = 17;
/// The ONNX IR version that opset 17 belongs to.
pub const IR_VERSION: i64 = 8;

/// What can go wrong exporting.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Checkpoint(#[from] diffpolicy_runtime::RuntimeError),
    #[error("the ONNX export cannot write this checkpoint: {0}")]
    Unsupported(String),
    #[error("{0} exists already: choose a new folder")]
    Exists(PathBuf),
    #[error("cannot write {path}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("tract: {0}")]
    Tract(String),
    #[error("cannot encode the sidecar: {0}")]
    Json(#[from] serde_json::Error),
}

pub type Result<T> = std::result::Result<T, ExportError>;

/// What [`export`] wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    pub dir: PathBuf,
    pub model: PathBuf,
    pub sidecar: PathBuf,
    /// Graph nodes and initializers.
    pub nodes: usize,
    pub initializers: usize,
    /// The network's parameters (with the image encoders').
    pub parameters: usize,
    pub ema: bool,
}

/// The ONNX model of a checkpoint's network, and its checkpoint (the weights left are the
/// normalizer's and whatever the network did not take).
pub fn model_proto(ck: &mut Checkpoint) -> Result<proto::ModelProto> {
    let refuse = |what: &str| Err(ExportError::Unsupported(format!("{what} (it writes the U-Net, the transformer and the image encoder; the native runtime and tch run it)")));
    if ck.point_cloud.is_some() {
        return refuse("policy.point_cloud (DP3's encoder)");
    }
    if let Some(cam) = ck.image.iter().flat_map(|i| i.cameras.iter()).find(|c| ck.tensors.contains(&format!("normalizer.params_dict.{c}.scale"))) {
        return refuse(&format!("camera `{cam}`'s own per-channel normalizer (the graph maps images by 2x - 1)"));
    }
    let mut g = graph::Graph::default();
    if let Some(cfg) = ck.transformer.clone() {
        transformer::build(&mut g, &mut ck.model, &cfg)?;
        std::mem::take(&mut ck.model).finish()?;
        return Ok(model(g, "transformer_for_diffusion", &format!("TransformerForDiffusion of a diffpolicy `{}` checkpoint; see policy.json", ck.kind.name())));
    }
    let image = ck.image.clone();
    let condition = match &image {
        Some(cfg) => unet1d::Condition::Images { cfg, weights: &mut ck.obs_encoder, state_dim: ck.obs_dim, n_obs_steps: ck.n_obs_steps },
        None => unet1d::Condition::Input,
    };
    unet1d::build(&mut g, &mut ck.model, &ck.unet, condition)?;
    // Every network weight must be in the graph: a tensor left over is a layer it does not write.
    std::mem::take(&mut ck.model).finish()?;
    std::mem::take(&mut ck.obs_encoder).finish()?;
    Ok(model(g, "conditional_unet1d", &format!("ConditionalUnet1D of a diffpolicy `{}` checkpoint; see policy.json", ck.kind.name())))
}

/// The model around a finished graph.
fn model(g: graph::Graph, name: &str, doc: &str) -> proto::ModelProto {
    proto::ModelProto {
        ir_version: Some(IR_VERSION),
        opset_import: vec![proto::OperatorSetIdProto { domain: Some(String::new()), version: Some(OPSET) }],
        producer_name: Some("diffpolicy".into()),
        producer_version: Some(env!("CARGO_PKG_VERSION").into()),
        doc_string: Some(doc.into()),
        graph: Some(g.finish(name)),
        ..Default::default()
    }
}

/// Writes `out/model.onnx` and `out/policy.json` for the checkpoint at `checkpoint`; `out` must
/// not exist (a failed export removes what it wrote).
pub fn export(checkpoint: &Path, out: &Path, prefer_ema: bool) -> Result<Exported> {
    if out.exists() {
        return Err(ExportError::Exists(out.to_path_buf()));
    }
    let mut ck = Checkpoint::read(checkpoint, prefer_ema)?;
    let parameters = ck.model.len_values() + ck.obs_encoder.len_values();
    let model = model_proto(&mut ck)?;
    let side = sidecar::Sidecar::new(&ck, checkpoint)?;
    let graph = model.graph.as_ref();
    let (nodes, initializers) = graph.map(|g| (g.node.len(), g.initializer.len())).unwrap_or_default();
    let write = || -> Result<Exported> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| ExportError::Io { path, source }
        };
        std::fs::create_dir_all(out).map_err(io(out))?;
        let model_path = out.join("model.onnx");
        std::fs::write(&model_path, model.encode_to_vec()).map_err(io(&model_path))?;
        let side_path = out.join("policy.json");
        std::fs::write(&side_path, serde_json::to_string_pretty(&side)?).map_err(io(&side_path))?;
        Ok(Exported { dir: out.to_path_buf(), model: model_path, sidecar: side_path, nodes, initializers, parameters, ema: ck.ema })
    };
    write().inspect_err(|_| {
        let _ = std::fs::remove_dir_all(out);
    })
}
