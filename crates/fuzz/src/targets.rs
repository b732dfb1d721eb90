//! The targets: one per reader of untrusted input, each with its real seeds.
//!
//! | target | reader | seeds |
//! |---|---|---|
//! | `pickle` | the restricted unpickler and the `.ckpt` payload (cfg, state dict) | the diffusion_policy fixture's `data.pkl` |
//! | `torch-zip` | a whole `.ckpt` (zip container, pickle, tensors) converted for loading | a small torch.save archive with a tensor and a cfg |
//! | `native-checkpoint` | the libtorch-free runtime's checkpoint reader and network loading | our v1 test checkpoints |
//! | `tch-checkpoint` | our checkpoints loaded into a tch policy (safetensors, metadata, config) | the same |
//! | `lerobot-config` | LeRobot `config.json` | the LeRobot fixture's |
//! | `lerobot-pretrained` | a whole `pretrained_model/` (config, processors, statistics, weights) | the LeRobot fixture |
//! | `zarr` | diffusion_policy replay buffers (`.zarray`, `.zgroup`, chunks, `episode_ends`) | a small store we write |
//! | `lerobot-dataset` | LeRobot v3 datasets (info.json, stats, parquet tables, mp4) and their items | the shared dataset fixture |
//! | `toml-config` | run configs and `--set` overrides | every preset |
//! | `proto-request` | the server's `Act` and `PredictChunk` requests, decoded and checked | requests built from the LeRobot fixture |
//! | `robomimic-hdf5` | robomimic hdf5 files (libhdf5 through `hdf5-metno`): `dataset info`, every demo's arrays, the training reader (obs keys, absolute actions, camera frames) | our h5py-written Can fixture (two demos with images) |
//!
//! Targets over several files mutate one file per case (chosen by the seed index) in a private
//! copy of the seed folder, and restore it after the case.
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use diffpolicy::fixtures::{fixture, workspace_root};
use diffpolicy::interop::{LeRobotConfig, LeRobotDiffusion, LoadedPolicy, PolicySpec};
use prost::Message;

use crate::Target;

/// Every target's name.
pub const NAMES: &[&str] =
    &["pickle", "torch-zip", "native-checkpoint", "tch-checkpoint", "lerobot-config", "lerobot-pretrained", "zarr", "lerobot-dataset", "toml-config", "proto-request", "robomimic-hdf5"];

/// Builds the target `name`.
///
/// # Errors
/// An unknown name, or seeds that cannot be read (a missing fixture).
pub fn make(name: &str) -> anyhow::Result<Box<dyn Target>> {
    Ok(match name {
        "pickle" => Box::new(Pickle::new()?),
        "torch-zip" => Box::new(TorchZip::new()?),
        "native-checkpoint" => Box::new(Checkpoints::new(false)?),
        "tch-checkpoint" => Box::new(Checkpoints::new(true)?),
        "lerobot-config" => Box::new(LeRobotConfigJson::new()?),
        "lerobot-pretrained" => Box::new(Folder::lerobot_pretrained()?),
        "zarr" => Box::new(Folder::zarr()?),
        "lerobot-dataset" => Box::new(Folder::lerobot_dataset()?),
        "toml-config" => Box::new(TomlConfig::new()?),
        "proto-request" => Box::new(Proto::new()?),
        "robomimic-hdf5" => Box::new(RobomimicHdf5::new()?),
        other => anyhow::bail!("unknown target `{other}` (targets: {})", NAMES.join(", ")),
    })
}

fn read(p: &Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))
}

/// The restricted unpickler and the payload reading, in memory.
struct Pickle {
    seeds: Vec<Vec<u8>>,
}

impl Pickle {
    fn new() -> anyhow::Result<Self> {
        let ckpt = fixture("dp_lowdim_ckpt/checkpoints/latest.ckpt")?;
        let mut z = zip::ZipArchive::new(std::fs::File::open(&ckpt)?)?;
        let name = z.file_names().filter_map(|n| n.ok()).find(|n| n.ends_with("/data.pkl")).map(|n| n.into_owned()).ok_or_else(|| anyhow::anyhow!("no data.pkl"))?;
        let mut pkl = Vec::new();
        std::io::Read::read_to_end(&mut z.by_name(&name)?, &mut pkl)?;
        Ok(Self { seeds: vec![pkl] })
    }
}

impl Target for Pickle {
    fn name(&self) -> &'static str {
        "pickle"
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn label(&self) -> &str {
        "data.pkl"
    }
    fn run(&mut self, input: &[u8], _: usize) -> Result<(), String> {
        let root = diffpolicy_torch_ckpt::unpickle(input, "latest.ckpt (data.pkl)").map_err(|e| e.to_string())?;
        // As `convert_ckpt` reports it: the file, then what is wrong.
        diffpolicy::interop::dp_ckpt::read_payload(&root, "latest.ckpt").map(|_| ()).map_err(|e| format!("latest.ckpt (data.pkl): {e}"))
    }
}

/// A whole `.ckpt` through `convert_ckpt`, from a temporary file.
struct TorchZip {
    seeds: Vec<Vec<u8>>,
    dir: tempfile::TempDir,
}

/// A protocol-2 pickle of `{"cfg": DictConfig(_content={"training": {"use_ema": False}}),
/// "state_dicts": {"model": OrderedDict(w=tensor(storage "0", 6 floats, (2, 3)))}}`.
fn small_payload() -> Vec<u8> {
    let s = |t: &str| {
        let mut v = vec![b'X'];
        v.extend_from_slice(&(t.len() as u32).to_le_bytes());
        v.extend_from_slice(t.as_bytes());
        v
    };
    let g = |m: &str, n: &str| format!("c{m}\n{n}\n").into_bytes();
    let mut b = vec![0x80, 2, b'}'];
    b.extend(s("cfg"));
    b.extend(g("omegaconf.dictconfig", "DictConfig"));
    b.extend([b')', 0x81, b'}']);
    b.extend(s("_content"));
    b.push(b'}');
    b.extend(s("training"));
    b.push(b'}');
    b.extend(s("use_ema"));
    b.extend([0x89, b's', b's', b's', b'b', b's']);
    b.extend(s("state_dicts"));
    b.push(b'}');
    b.extend(s("model"));
    b.extend(g("collections", "OrderedDict"));
    b.extend([b')', b'R']);
    b.extend(s("w"));
    b.extend(g("torch._utils", "_rebuild_tensor_v2"));
    b.extend([b'(', b'(']);
    b.extend(s("storage"));
    b.extend(g("torch", "FloatStorage"));
    b.extend(s("0"));
    b.extend(s("cpu"));
    b.extend([b'K', 6, b't', b'Q', b'K', 0, b'K', 2, b'K', 3, 0x86, b'K', 3, b'K', 1, 0x86, 0x89]);
    b.extend(g("collections", "OrderedDict"));
    b.extend([b')', b'R', b't', b'R', b's', b's', b's', b'.']);
    b
}

fn small_archive() -> anyhow::Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    {
        let mut z = zip::ZipWriter::new(&mut out);
        let o = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
        z.start_file("archive/data.pkl", o)?;
        z.write_all(&small_payload())?;
        z.start_file("archive/byteorder", o)?;
        z.write_all(b"little")?;
        z.start_file("archive/data/0", o)?;
        let v: Vec<u8> = (0..6).flat_map(|i| (i as f32).to_le_bytes()).collect();
        z.write_all(&v)?;
        z.finish()?;
    }
    Ok(out.into_inner())
}

impl TorchZip {
    fn new() -> anyhow::Result<Self> {
        let a = small_archive()?;
        let dir = tempfile::tempdir()?;
        // The seed must itself be accepted, or the mutations start from a refusal.
        std::fs::write(dir.path().join("fuzz.ckpt"), &a)?;
        diffpolicy::interop::dp_ckpt::convert_ckpt(&dir.path().join("fuzz.ckpt"), &dir.path().join("out"))?;
        Ok(Self { seeds: vec![a], dir })
    }
}

impl Target for TorchZip {
    fn name(&self) -> &'static str {
        "torch-zip"
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn label(&self) -> &str {
        "fuzz.ckpt"
    }
    fn run(&mut self, input: &[u8], _: usize) -> Result<(), String> {
        let p = self.dir.path().join("fuzz.ckpt");
        std::fs::write(&p, input).map_err(|e| format!("harness: {e}"))?;
        diffpolicy::interop::dp_ckpt::convert_ckpt(&p, &self.dir.path().join("out")).map_err(|e| e.to_string())
    }
}

/// Our checkpoints, on the native runtime (in memory) or into a tch policy (from a file).
struct Checkpoints {
    seeds: Vec<Vec<u8>>,
    tch: bool,
    dir: tempfile::TempDir,
}

impl Checkpoints {
    fn new(tch: bool) -> anyhow::Result<Self> {
        let data = workspace_root().join("crates/core/tests/data/checkpoints_v1");
        let seeds = ["diffusion.safetensors", "bc_mse.safetensors", "consistency.safetensors"].iter().map(|n| read(&data.join(n))).collect::<anyhow::Result<_>>()?;
        Ok(Self { seeds, tch, dir: tempfile::tempdir()? })
    }
}

impl Target for Checkpoints {
    fn name(&self) -> &'static str {
        if self.tch {
            "tch-checkpoint"
        } else {
            "native-checkpoint"
        }
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn label(&self) -> &str {
        "fuzz.safetensors"
    }
    fn run(&mut self, input: &[u8], _: usize) -> Result<(), String> {
        let p = self.dir.path().join("fuzz.safetensors");
        if self.tch {
            std::fs::write(&p, input).map_err(|e| format!("harness: {e}"))?;
            return diffpolicy::policy::checkpoint::load_policy(&p, true).map(|_| ()).map_err(|e| format!("{e:#}"));
        }
        use diffpolicy_runtime::checkpoint::Checkpoint;
        use diffpolicy_runtime::policy::{LoadOptions, NativePolicy};
        let ck = Checkpoint::from_bytes(input, &p, true).map_err(|e| e.to_string())?;
        NativePolicy::from_checkpoint(ck, &LoadOptions { threads: 1, ..Default::default() }).map(|_| ()).map_err(|e| e.to_string())
    }
}

/// A robomimic hdf5 file, from a temporary file (libhdf5 reads files, not memory): opened, listed
/// as `dataset info` lists it, every demo read whole, then read as training data would be, low-dim
/// with absolute actions and with a camera.
struct RobomimicHdf5 {
    seeds: Vec<Vec<u8>>,
    dir: tempfile::TempDir,
}

impl RobomimicHdf5 {
    fn new() -> anyhow::Result<Self> {
        let f = workspace_root().join("crates/robomimic/tests/data/robomimic_fixture.hdf5");
        let t = Self { seeds: vec![read(&f)?], dir: tempfile::tempdir()? };
        let p = t.dir.path().join("fuzz.hdf5");
        std::fs::write(&p, &t.seeds[0])?;
        Self::read_all(&p).map_err(|e| anyhow::anyhow!("the seed itself is refused: {e}"))?;
        Ok(t)
    }

    fn read_all(p: &Path) -> Result<(), String> {
        use diffpolicy::policy::image_obs::ImageObsConfig;
        let file = diffpolicy_robomimic::RobomimicFile::open(p).map_err(|e| e.to_string())?;
        file.info().map_err(|e| e.to_string())?;
        for demo in file.demos() {
            file.read_demo(demo).map_err(|e| e.to_string())?;
        }
        let cfg: diffpolicy::config::RobomimicConfig = serde_json::from_value(serde_json::json!({"task": "can"})).map_err(|e| format!("harness: {e}"))?;
        diffpolicy::tasks::robomimic::episodes(p, &cfg, None).map_err(|e| format!("{e:#}"))?;
        // The fixture's eye-in-hand frames are 84×84 (its agentview ones 8×8).
        let mut image = ImageObsConfig { cameras: vec!["robot0_eye_in_hand_image".into()], ..ImageObsConfig::default() };
        image.encoder.image_shape = [3, 84, 84];
        diffpolicy::tasks::robomimic::episodes(p, &cfg, Some(&image)).map(|_| ()).map_err(|e| format!("{e:#}"))
    }
}

impl Target for RobomimicHdf5 {
    fn name(&self) -> &'static str {
        "robomimic-hdf5"
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn label(&self) -> &str {
        "fuzz.hdf5"
    }
    fn run(&mut self, input: &[u8], _: usize) -> Result<(), String> {
        let p = self.dir.path().join("fuzz.hdf5");
        std::fs::write(&p, input).map_err(|e| format!("harness: {e}"))?;
        Self::read_all(&p)
    }
}

/// LeRobot's config.json, in memory.
struct LeRobotConfigJson {
    seeds: Vec<Vec<u8>>,
}

impl LeRobotConfigJson {
    fn new() -> anyhow::Result<Self> {
        Ok(Self { seeds: vec![read(&fixture("lerobot_diffusion_small/pretrained_model/config.json")?)?] })
    }
}

impl Target for LeRobotConfigJson {
    fn name(&self) -> &'static str {
        "lerobot-config"
    }
    fn text(&self) -> bool {
        true
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn label(&self) -> &str {
        "config.json"
    }
    fn run(&mut self, input: &[u8], _: usize) -> Result<(), String> {
        let text = String::from_utf8_lossy(input);
        LeRobotConfig::from_json(&text, Path::new("config.json")).map(|_| ()).map_err(|e| e.to_string())
    }
}

/// A folder of files read together: one file mutated per case in a private copy.
struct Folder {
    name: &'static str,
    /// The copy the reader runs on.
    dir: tempfile::TempDir,
    /// The mutable files (relative paths), one seed each.
    files: Vec<PathBuf>,
    seeds: Vec<Vec<u8>>,
    label: String,
    /// The folder the reader opens (`dir/sub`).
    root: PathBuf,
    run: fn(&Path) -> Result<(), String>,
}

fn copy_tree(src: &Path, dst: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d)? {
            let p = e?.path();
            let rel = p.strip_prefix(src)?.to_path_buf();
            if p.is_dir() {
                std::fs::create_dir_all(dst.join(&rel))?;
                stack.push(p);
            } else {
                std::fs::create_dir_all(dst.join(&rel).parent().unwrap_or(dst))?;
                std::fs::copy(&p, dst.join(&rel))?;
                files.push(rel);
            }
        }
    }
    files.sort();
    Ok(files)
}

impl Folder {
    fn new(name: &'static str, src: &Path, sub: &str, label: &str, keep: impl Fn(&Path) -> bool, run: fn(&Path) -> Result<(), String>) -> anyhow::Result<Self> {
        let dir = tempfile::tempdir()?;
        let root = dir.path().join(sub);
        std::fs::create_dir_all(&root)?;
        let files: Vec<PathBuf> = copy_tree(src, &root)?.into_iter().filter(|f| keep(f)).collect();
        let seeds = files.iter().map(|f| read(&root.join(f))).collect::<anyhow::Result<_>>()?;
        let f = Self { name, files: files.iter().map(|f| Path::new(sub).join(f)).collect(), seeds, label: label.to_string(), root, dir, run };
        (f.run)(&f.root).map_err(|e| anyhow::anyhow!("the seed folder itself is refused: {e}"))?;
        Ok(f)
    }

    fn lerobot_pretrained() -> anyhow::Result<Self> {
        Self::new("lerobot-pretrained", &fixture("lerobot_diffusion_small/pretrained_model")?, "pretrained_model", "pretrained_model", |_| true, |root| {
            LeRobotDiffusion::load(root, tch::Device::Cpu).map(|_| ()).map_err(|e| format!("{e}: {}", std::error::Error::source(&e).map(|s| s.to_string()).unwrap_or_default()))
        })
    }

    fn zarr() -> anyhow::Result<Self> {
        use diffpolicy_replay_buffer::{write_replay_buffer, Column, Field};
        let src = tempfile::tempdir()?;
        let store = src.path().join("fuzz.zarr");
        let n = 12usize;
        let state: Vec<f32> = (0..n * 2).map(|i| i as f32 * 0.5).collect();
        let action: Vec<f32> = (0..n * 2).map(|i| i as f32 - 3.0).collect();
        let img: Vec<u8> = (0..n * 4 * 4 * 3).map(|i| (i % 251) as u8).collect();
        write_replay_buffer(
            &store,
            &[Field::new("state", &[2], Column::F32(&state)), Field::new("action", &[2], Column::F32(&action)), Field::new("img", &[4, 4, 3], Column::U8(&img))],
            &[5, 12],
            true,
        )?;
        Self::new("zarr", &store, "fuzz.zarr", "fuzz.zarr", |_| true, |root| {
            let rb = diffpolicy_replay_buffer::ReplayBuffer::open(root).map_err(|e| e.to_string())?;
            for k in rb.data_keys().iter().map(|k| k.to_string()).collect::<Vec<_>>() {
                let rows = rb.info(&k).map_err(|e| e.to_string())?.rows();
                rb.read_rows_column(&k, 0..rows).map_err(|e| e.to_string())?;
            }
            for i in 0..rb.n_episodes() {
                rb.episode_range(i).map_err(|e| e.to_string())?;
            }
            Ok(())
        })
    }

    fn lerobot_dataset() -> anyhow::Result<Self> {
        Self::new("lerobot-dataset", &fixture("lerobot_dataset_v3/dataset")?, "dataset", "dataset", |_| true, |root| {
            use diffpolicy_lerobot_dataset as lr;
            let ds = lr::LeRobotDataset::open(root).map_err(|e| e.to_string())?;
            let n = ds.len() as i64;
            let req = lr::ItemsRequest { obs: lr::Window::frames(vec![-1, 0]), action: lr::Window::frames((0..4).collect()), indices: vec![0, n / 2, (n - 1).max(0)], skip_video: false };
            lr::items(&ds, &req).map(|_| ()).map_err(|e| e.to_string())
        })
    }
}

impl Target for Folder {
    fn name(&self) -> &'static str {
        self.name
    }
    fn text(&self) -> bool {
        // Half the files of these folders are JSON; the text mutations help there and do no
        // harm on binary files.
        true
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn label(&self) -> &str {
        &self.label
    }
    fn run(&mut self, input: &[u8], seed_index: usize) -> Result<(), String> {
        let file = self.dir.path().join(&self.files[seed_index]);
        std::fs::write(&file, input).map_err(|e| format!("harness: {e}"))?;
        // The seed file is put back however the reader ends, a panic included: a mutated file
        // left behind would make every later case read it (a cascade of one finding).
        struct Restore<'a>(&'a Path, &'a [u8]);
        impl Drop for Restore<'_> {
            fn drop(&mut self) {
                let _ = std::fs::write(self.0, self.1);
            }
        }
        let _restore = Restore(&file, &self.seeds[seed_index]);
        (self.run)(&self.root)
    }
}

/// Run configs (TOML) and `--set` overrides.
struct TomlConfig {
    seeds: Vec<Vec<u8>>,
}

impl TomlConfig {
    fn new() -> anyhow::Result<Self> {
        let mut seeds: Vec<Vec<u8>> = diffpolicy::config::preset_summaries()
            .iter()
            .map(|(name, _)| diffpolicy::config::preset_text(name).map(|t| t.as_bytes().to_vec()))
            .collect::<Result<_, _>>()?;
        // `--set` values, one per line, applied to the default preset.
        seeds.push(b"#set\ntrain.lr=1e-4\npolicy.horizon=16\ntrain.steps=100\npolicy.scheduler.num_train_timesteps=100\neval.episodes=5\n".to_vec());
        Ok(Self { seeds })
    }
}

impl Target for TomlConfig {
    fn name(&self) -> &'static str {
        "toml-config"
    }
    fn text(&self) -> bool {
        true
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn label(&self) -> &str {
        "fuzz.toml"
    }
    fn run(&mut self, input: &[u8], _: usize) -> Result<(), String> {
        use diffpolicy::config::RunConfig;
        let text = String::from_utf8_lossy(input);
        let cfg = match text.strip_prefix("#set\n") {
            Some(sets) => {
                let sets: Vec<String> = sets.lines().map(str::to_string).collect();
                RunConfig::preset("pusht-dp-cpu").map_err(|e| e.to_string())?.with_overrides(&sets).map_err(|e| e.to_string())?
            }
            None => RunConfig::from_toml_str(&text, "fuzz.toml").map_err(|e| e.to_string())?,
        };
        cfg.validate().map_err(|e| e.to_string())
    }
}

/// The server's requests: decoded, then checked against a policy's spec as the handlers do.
struct Proto {
    seeds: Vec<Vec<u8>>,
    spec: PolicySpec,
}

impl Proto {
    fn new() -> anyhow::Result<Self> {
        use diffpolicy_serve::proto::{value, ActRequest, DType, Observation, PredictChunkRequest, Tensor as Wire, Value};
        let loaded = LoadedPolicy::load(&fixture("lerobot_diffusion_small/pretrained_model")?, tch::Device::Cpu, None)?;
        let wire = |n: usize, shape: &[i64]| Value { kind: Some(value::Kind::Tensor(Wire { shape: shape.to_vec(), dtype: DType::DtypeFloat32 as i32, data: (0..n).flat_map(|i| ((i % 7) as f32 / 7.0).to_le_bytes()).collect() })) };
        let obs = || Observation { features: BTreeMap::from([("observation.state".to_string(), wire(2, &[2])), ("observation.image".to_string(), wire(3 * 96 * 96, &[3, 96, 96]))]) };
        let act = ActRequest { session: "s".into(), observation: Some(obs()), seed: Some(3) }.encode_to_vec();
        let chunk = PredictChunkRequest { window: vec![obs(), obs()], seed: None, noise: None }.encode_to_vec();
        // A request with a tiny image, so that the mutations reach the structure, not pixels.
        let small = ActRequest { session: "s".into(), observation: Some(Observation { features: BTreeMap::from([("observation.state".to_string(), wire(2, &[2])), ("observation.image".to_string(), wire(12, &[3, 2, 2]))]) }), seed: None }.encode_to_vec();
        Ok(Self { seeds: vec![act, chunk, small], spec: loaded.spec().clone() })
    }
}

impl Target for Proto {
    fn name(&self) -> &'static str {
        "proto-request"
    }
    fn seeds(&self) -> &[Vec<u8>] {
        &self.seeds
    }
    fn label(&self) -> &str {
        ""
    }
    fn run(&mut self, input: &[u8], seed_index: usize) -> Result<(), String> {
        use diffpolicy_serve::convert::observation_to_tensors;
        use diffpolicy_serve::proto::{ActRequest, PredictChunkRequest};
        let status = |s: tonic::Status| format!("{}: {}", s.code(), s.message());
        if seed_index == 1 {
            let r = PredictChunkRequest::decode(input).map_err(|e| format!("`PredictChunkRequest`: not valid protobuf: {e}"))?;
            for (i, o) in r.window.iter().enumerate() {
                observation_to_tensors(o, &self.spec, &format!("window[{i}]")).map_err(status)?;
            }
            return Ok(());
        }
        let r = ActRequest::decode(input).map_err(|e| format!("`ActRequest`: not valid protobuf: {e}"))?;
        let o = r.observation.as_ref().ok_or_else(|| "`observation`: missing".to_string())?;
        observation_to_tensors(o, &self.spec, "observation").map(|_| ()).map_err(status)
    }
}

