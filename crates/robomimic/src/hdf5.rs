//! Reading robomimic's hdf5 datasets (robomimic `docs/datasets/overview.md`).
//!
//! The layout:
//!
//! ```text
//! data                      attrs: total (int), env_args (JSON string: env_name, type, env_kwargs)
//! data/demo_N               attrs: num_samples (int), model_file (MJCF XML string)
//!     actions               (N, A)     delta actions in [-1, 1]
//!     actions_abs           (N, A)     optional: the controller's absolute goals (our generator)
//!     rewards, dones        (N,)
//!     states                (N, S)     flattened MuJoCo sim state
//!     obs/<key>             (N, D) f32/f64 low-dim, or (N, H, W, C) u8 images (HWC)
//!     next_obs/<key>        as obs, one step later
//! mask/<filter_key>         (M,) byte strings naming demos: train, valid, ...
//! ```
//!
//! Demos are listed as robomimic sorts them, by the number after `demo_` (`demo_2` before
//! `demo_10`). robosuite 1.5 calls the object vector `object-state` where robomimic's released
//! datasets (robosuite 1.2) say `object`; [`canonical_obs_key`] maps the first to the second.
//!
//! Nothing here panics on file contents: every problem is a [`RobomimicError`] naming the file,
//! the group and the key, and a dataset whose declared size is over the limit is refused before
//! anything is allocated. The limit is the smaller of [`DEFAULT_MAX_DATASET_BYTES`] and what the
//! file could hold: [`MAX_EXPANSION`] bytes per byte of the file (deflate's largest ratio), at
//! least 1 MiB. A dataset's declared shape is only a header field, and a dataset with no stored
//! data reads as its fill value, so without this bound a few bytes could ask for gigabytes.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use hdf5::types::{
    FixedAscii, FixedUnicode, FloatSize, IntSize, TypeDescriptor, VarLenAscii, VarLenUnicode,
};
use hdf5::{Container, Group, LocationType};
use hdf5_metno as hdf5;

use crate::array::{shape_numel, Array, ArrayData, Dtype};
use crate::error::{Result, RobomimicError};

/// The largest dataset read by default: 16 GiB.
pub const DEFAULT_MAX_DATASET_BYTES: u64 = 16 << 30;

/// The most bytes a dataset may decode to per byte of its file: deflate (gzip, robomimic's and
/// h5py's filter) cannot expand data by more than about 1032:1.
pub const MAX_EXPANSION: u64 = 1032;

/// The largest dataset a file of `file_len` bytes can plausibly hold (at least 1 MiB).
fn plausible_bytes(file_len: u64) -> u64 {
    file_len.saturating_mul(MAX_EXPANSION).max(1 << 20)
}

/// robosuite 1.5's name for robomimic's `object` observation.
pub const OBJECT_STATE_KEY: &str = "object-state";

/// The per-demo datasets (beside `obs/` and `next_obs/`) this reader knows.
const DEMO_ARRAY_KEYS: [&str; 5] = ["actions", "actions_abs", "rewards", "dones", "states"];

/// robomimic's name for an observation key: `object-state` (robosuite 1.5) becomes `object`.
pub fn canonical_obs_key(key: &str) -> &str {
    if key == OBJECT_STATE_KEY {
        "object"
    } else {
        key
    }
}

/// The sort key robomimic uses for demo names, `int(name[5:])`; names that are not `demo_<int>`
/// go after, in byte order.
fn demo_sort_key(name: &str) -> (u8, u64, &str) {
    match name
        .strip_prefix("demo_")
        .and_then(|n| n.parse::<u64>().ok())
    {
        Some(n) => (0, n, name),
        None => (1, 0, name),
    }
}

/// `data.attrs["env_args"]`: what robomimic needs to re-create the environment.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(from = "RawEnvArgs")]
pub struct EnvArgs {
    /// robosuite's environment class, e.g. `PickPlaceCan`, `NutAssemblySquare`, `TwoArmTransport`.
    pub env_name: String,
    /// robomimic's `EnvType`: 1 robosuite, 2 gym, 3 ibc. robomimic stores it as `type`; some
    /// writers (ours included) add `env_type` too.
    #[serde(rename = "type")]
    pub env_type: i64,
    /// The keyword arguments of `suite.make` (robots, controller_configs, control_freq, ...).
    pub env_kwargs: serde_json::Value,
}

/// `env_args` as stored: `type` or `env_type` (either, or both).
#[derive(serde::Deserialize)]
struct RawEnvArgs {
    env_name: String,
    #[serde(rename = "type")]
    kind: Option<i64>,
    env_type: Option<i64>,
    #[serde(default = "empty_object")]
    env_kwargs: serde_json::Value,
}

impl From<RawEnvArgs> for EnvArgs {
    fn from(r: RawEnvArgs) -> Self {
        // robomimic's own key wins; 1 (robosuite) when neither is stored.
        Self { env_name: r.env_name, env_type: r.kind.or(r.env_type).unwrap_or(1), env_kwargs: r.env_kwargs }
    }
}

fn empty_object() -> serde_json::Value {
    serde_json::Value::Object(serde_json::Map::new())
}

/// Which parts of a demo [`RobomimicFile::read_demo_with`] reads.
#[derive(Clone, Debug)]
pub struct DemoRead {
    /// `None`: every `obs/<key>`; otherwise these keys (robomimic names: `object` also finds
    /// `object-state`), each of which must exist.
    pub obs_keys: Option<Vec<String>>,
    /// Read `next_obs/` (the same keys as `obs`).
    pub next_obs: bool,
    /// Read `states`.
    pub states: bool,
}

impl Default for DemoRead {
    fn default() -> Self {
        Self {
            obs_keys: None,
            next_obs: true,
            states: true,
        }
    }
}

/// One demonstration, `data/demo_N`.
///
/// # Shapes
/// With `T = num_samples`: `actions` and `actions_abs` `(T, A)`, `rewards` and `dones` `(T,)`,
/// `states` `(T, S)`, `obs[key]` and `next_obs[key]` `(T, ...)`: `(T, D)` low-dim, `(T, H, W, C)`
/// `u8` images.
#[derive(Clone, Debug, PartialEq)]
pub struct Demo {
    /// `demo_N`.
    pub name: String,
    /// The `num_samples` attribute, checked against every array read.
    pub num_samples: usize,
    /// The `model_file` attribute (MJCF XML), when present.
    pub model_file: Option<String>,
    pub actions: Array,
    pub actions_abs: Option<Array>,
    pub rewards: Option<Array>,
    pub dones: Option<Array>,
    pub states: Option<Array>,
    /// Keyed by robomimic's names ([`canonical_obs_key`]).
    pub obs: BTreeMap<String, Array>,
    /// Empty when not read or not in the file.
    pub next_obs: BTreeMap<String, Array>,
}

/// One key of [`DatasetInfo`]: a dataset present in the demos.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct KeyInfo {
    /// Path inside a demo: `actions`, `obs/object`, `next_obs/agentview_image`, ...
    pub key: String,
    /// The name in the file when it differs from `key` (`obs/object-state`).
    pub stored_key: Option<String>,
    /// The type read into memory.
    pub dtype: Dtype,
    /// The type in the file, in numpy's words (`float32`, `uint8`, `int64`, `bool`).
    pub stored_dtype: String,
    /// Shape of one step (the shape without its first axis).
    pub step_shape: Vec<usize>,
    /// How many demos have this key.
    pub demos: usize,
}

/// A summary of a robomimic file, from its metadata alone: [`RobomimicFile::info`].
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetInfo {
    pub file: PathBuf,
    pub env_args: EnvArgs,
    /// Sorted as robomimic sorts them.
    pub demos: Vec<String>,
    /// `num_samples` of each demo, in the order of `demos`.
    pub num_samples: Vec<usize>,
    /// The sum of `num_samples`.
    pub total_samples: u64,
    /// The `total` attribute of `data`, as stored.
    pub total_attr: Option<u64>,
    pub masks: BTreeMap<String, Vec<String>>,
    /// Sorted by key.
    pub keys: Vec<KeyInfo>,
}

impl fmt::Display for DatasetInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "file: {}", self.file.display())?;
        writeln!(
            f,
            "env: {} (type {})",
            self.env_args.env_name, self.env_args.env_type
        )?;
        let (min, max) = (
            self.num_samples.iter().min().copied().unwrap_or(0),
            self.num_samples.iter().max().copied().unwrap_or(0),
        );
        write!(
            f,
            "demos: {}, samples: {} (per demo {min}..={max})",
            self.demos.len(),
            self.total_samples
        )?;
        match self.total_attr {
            Some(t) if t == self.total_samples => writeln!(f)?,
            Some(t) => writeln!(f, ", but the `total` attribute says {t}")?,
            None => writeln!(f, ", no `total` attribute")?,
        }
        if self.masks.is_empty() {
            writeln!(f, "masks: none")?;
        } else {
            let masks: Vec<String> = self
                .masks
                .iter()
                .map(|(k, v)| format!("{k} ({})", v.len()))
                .collect();
            writeln!(f, "masks: {}", masks.join(", "))?;
        }
        writeln!(f, "keys:")?;
        let width = self.keys.iter().map(|k| k.key.len()).max().unwrap_or(0);
        for k in &self.keys {
            write!(
                f,
                "  {:width$}  {:<7} {:<14} {} demos",
                k.key,
                k.stored_dtype,
                format!("{:?}", k.step_shape),
                k.demos
            )?;
            if let Some(stored) = &k.stored_key {
                write!(f, " (stored as `{stored}`)")?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

/// An open robomimic hdf5 file. Opening reads and checks the metadata of `data` and `mask`
/// (env_args, the demo list, the masks); the arrays are read on demand.
pub struct RobomimicFile {
    path: PathBuf,
    file: hdf5::File,
    env_args: EnvArgs,
    total_attr: Option<u64>,
    demos: Vec<String>,
    masks: BTreeMap<String, Vec<String>>,
    max_dataset_bytes: u64,
    /// [`plausible_bytes`] of the file's length: `max_dataset_bytes` never exceeds it.
    plausible_bytes: u64,
}

impl fmt::Debug for RobomimicFile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RobomimicFile")
            .field("path", &self.path)
            .field("env_name", &self.env_args.env_name)
            .field("demos", &self.demos.len())
            .finish_non_exhaustive()
    }
}

/// The memory type a stored dataset is read as.
#[derive(Clone, Copy, Debug)]
enum Stored {
    F32,
    F64,
    U8,
    /// Any other integer that fits in i64 (read through HDF5's conversion).
    Int,
    /// uint64, checked to fit in i64.
    U64,
    /// h5py's bool (an HDF5 enum).
    Bool,
}

impl Stored {
    fn dtype(self) -> Dtype {
        match self {
            Self::F32 => Dtype::F32,
            Self::F64 => Dtype::F64,
            Self::U8 => Dtype::U8,
            Self::Int | Self::U64 | Self::Bool => Dtype::I64,
        }
    }
}

fn numpy_name(desc: &TypeDescriptor) -> String {
    match desc {
        TypeDescriptor::Integer(s) => format!("int{}", *s as usize * 8),
        TypeDescriptor::Unsigned(s) => format!("uint{}", *s as usize * 8),
        TypeDescriptor::Float(s) => format!("float{}", *s as usize * 8),
        TypeDescriptor::Boolean => "bool".to_owned(),
        other => other.to_string(),
    }
}

fn classify(desc: &TypeDescriptor) -> Option<Stored> {
    match desc {
        TypeDescriptor::Float(FloatSize::U4) => Some(Stored::F32),
        TypeDescriptor::Float(FloatSize::U8) => Some(Stored::F64),
        TypeDescriptor::Unsigned(IntSize::U1) => Some(Stored::U8),
        TypeDescriptor::Unsigned(IntSize::U8) => Some(Stored::U64),
        TypeDescriptor::Unsigned(_) | TypeDescriptor::Integer(_) => Some(Stored::Int),
        TypeDescriptor::Boolean => Some(Stored::Bool),
        _ => None,
    }
}

/// A dataset of a demo seen by [`RobomimicFile::info`].
struct Found {
    key: String,
    /// The name in the file when it differs from `key`.
    stored_key: Option<String>,
    stored: Stored,
    stored_dtype: String,
    shape: Vec<usize>,
}

/// Context for errors: the file, the group and the key.
#[derive(Clone, Copy)]
struct At<'a> {
    file: &'a Path,
    group: &'a str,
    key: &'a str,
}

impl At<'_> {
    fn hdf5(&self, source: hdf5::Error) -> RobomimicError {
        RobomimicError::Hdf5 {
            file: self.file.to_owned(),
            group: self.group.to_owned(),
            key: self.key.to_owned(),
            source,
        }
    }

    fn unsupported(&self, dtype: String) -> RobomimicError {
        RobomimicError::UnsupportedDtype {
            file: self.file.to_owned(),
            group: self.group.to_owned(),
            key: self.key.to_owned(),
            dtype,
        }
    }

    fn bad(&self, reason: impl Into<String>) -> RobomimicError {
        RobomimicError::BadValue {
            file: self.file.to_owned(),
            group: self.group.to_owned(),
            key: self.key.to_owned(),
            reason: reason.into(),
        }
    }

    fn wrong_rank(&self, shape: &[usize], expected: &'static str) -> RobomimicError {
        RobomimicError::WrongRank {
            file: self.file.to_owned(),
            group: self.group.to_owned(),
            key: self.key.to_owned(),
            shape: shape.to_vec(),
            expected,
        }
    }

    fn length(&self, len: usize, expected: usize, against: &str) -> RobomimicError {
        RobomimicError::LengthMismatch {
            file: self.file.to_owned(),
            group: self.group.to_owned(),
            key: self.key.to_owned(),
            len,
            expected,
            against: against.to_owned(),
        }
    }
}

fn fixed_ascii<const N: usize>(c: &Container) -> hdf5::Result<Vec<Vec<u8>>> {
    Ok(c.read_raw::<FixedAscii<N>>()?
        .iter()
        .map(|s| s.as_bytes().to_vec())
        .collect())
}

fn fixed_unicode<const N: usize>(c: &Container) -> hdf5::Result<Vec<Vec<u8>>> {
    Ok(c.read_raw::<FixedUnicode<N>>()?
        .iter()
        .map(|s| s.as_bytes().to_vec())
        .collect())
}

/// The raw bytes of each element of a string dataset or attribute (fixed or variable length,
/// ASCII or UTF-8), at most `max_bytes` in all for fixed-length ones.
fn read_string_bytes(c: &Container, at: At<'_>, max_bytes: u64) -> Result<Vec<Vec<u8>>> {
    let desc = c
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| at.hdf5(e))?;
    let count = c.space().map_err(|e| at.hdf5(e))?.size();
    let fixed = |len: usize| -> Result<Vec<Vec<u8>>> {
        // A memory capacity strictly above the stored length keeps the whole string.
        let capacity = [16usize, 64, 256, 1024, 4096, 65536]
            .into_iter()
            .find(|&n| n > len)
            .ok_or_else(|| at.unsupported(format!("fixed-length string of {len} bytes")))?;
        let bytes = (count as u64).saturating_mul(capacity as u64);
        if bytes > max_bytes {
            return Err(RobomimicError::TooLarge {
                file: at.file.to_owned(),
                group: at.group.to_owned(),
                key: at.key.to_owned(),
                bytes,
                limit: max_bytes,
            });
        }
        let ascii = matches!(desc, TypeDescriptor::FixedAscii(_));
        let read = match (capacity, ascii) {
            (16, true) => fixed_ascii::<16>(c),
            (64, true) => fixed_ascii::<64>(c),
            (256, true) => fixed_ascii::<256>(c),
            (1024, true) => fixed_ascii::<1024>(c),
            (4096, true) => fixed_ascii::<4096>(c),
            (_, true) => fixed_ascii::<65536>(c),
            (16, false) => fixed_unicode::<16>(c),
            (64, false) => fixed_unicode::<64>(c),
            (256, false) => fixed_unicode::<256>(c),
            (1024, false) => fixed_unicode::<1024>(c),
            (4096, false) => fixed_unicode::<4096>(c),
            (_, false) => fixed_unicode::<65536>(c),
        };
        read.map_err(|e| at.hdf5(e))
    };
    match desc {
        TypeDescriptor::VarLenUnicode => Ok(c
            .read_raw::<VarLenUnicode>()
            .map_err(|e| at.hdf5(e))?
            .iter()
            .map(|s| s.as_bytes().to_vec())
            .collect()),
        TypeDescriptor::VarLenAscii => Ok(c
            .read_raw::<VarLenAscii>()
            .map_err(|e| at.hdf5(e))?
            .iter()
            .map(|s| s.as_bytes().to_vec())
            .collect()),
        TypeDescriptor::FixedAscii(len) | TypeDescriptor::FixedUnicode(len) => fixed(len),
        other => Err(at.unsupported(format!("{other} (expected a string)"))),
    }
}

fn utf8(bytes: Vec<u8>, at: At<'_>) -> Result<String> {
    String::from_utf8(bytes).map_err(|source| RobomimicError::NotUtf8 {
        file: at.file.to_owned(),
        group: at.group.to_owned(),
        key: at.key.to_owned(),
        source,
    })
}

/// A string attribute or one-element string dataset.
fn read_one_string(c: &Container, at: At<'_>, max_bytes: u64) -> Result<String> {
    let mut all = read_string_bytes(c, at, max_bytes)?;
    if all.len() != 1 {
        return Err(at.bad(format!("expected one string, found {}", all.len())));
    }
    utf8(all.remove(0), at)
}

fn has_attr(g: &Group, at: At<'_>) -> Result<bool> {
    Ok(g.attr_names()
        .map_err(|e| at.hdf5(e))?
        .iter()
        .any(|n| n == at.key))
}

/// A scalar (or one-element) non-negative integer attribute.
fn read_count_attr(g: &Group, at: At<'_>) -> Result<Option<u64>> {
    if !has_attr(g, at)? {
        return Ok(None);
    }
    let attr = g.attr(at.key).map_err(|e| at.hdf5(e))?;
    let desc = attr
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| at.hdf5(e))?;
    let values: Vec<i128> = match desc {
        TypeDescriptor::Unsigned(_) => attr
            .read_raw::<u64>()
            .map_err(|e| at.hdf5(e))?
            .into_iter()
            .map(i128::from)
            .collect(),
        TypeDescriptor::Integer(_) => attr
            .read_raw::<i64>()
            .map_err(|e| at.hdf5(e))?
            .into_iter()
            .map(i128::from)
            .collect(),
        other => {
            return Err(at.unsupported(format!("{} (expected an integer)", numpy_name(&other))))
        }
    };
    match values.as_slice() {
        [v] => u64::try_from(*v)
            .map(Some)
            .map_err(|_| at.bad(format!("{v} is negative"))),
        _ => Err(at.bad(format!("expected one integer, found {}", values.len()))),
    }
}

/// `group` is a child group of `parent` (a link to something else, or nothing: `false`).
fn child_kind(parent: &Group, name: &str) -> Option<LocationType> {
    if !parent.link_exists(name) {
        return None;
    }
    parent.loc_type_by_name(name).ok()
}

fn member_names(g: &Group, at: At<'_>) -> Result<Vec<String>> {
    g.member_names().map_err(|e| at.hdf5(e))
}

impl RobomimicFile {
    /// Opens `path` and reads its metadata: `data.attrs["env_args"]` (required), `total`, the
    /// demo names and the masks (each must name demos of `data`).
    ///
    /// libhdf5 is C and can crash on a malformed file (one such file is in the fuzz findings), so
    /// the file is first read whole — metadata, every demo, every key — in a forked child process
    /// ([`crate::isolation`]); a crash there is a [`RobomimicError::ReaderCrashed`] naming the
    /// file, and only a file that read cleanly is opened here.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        crate::isolation::probe(path, || {
            if let Ok(f) = Self::open_in_process(path) {
                let _ = f.info();
                for demo in f.demos() {
                    let _ = f.read_demo(demo);
                }
            }
        })?;
        Self::open_in_process(path)
    }

    /// [`RobomimicFile::open`] without the child-process read first: for files this process
    /// wrote or already read that way.
    pub fn open_in_process(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_owned();
        let file = hdf5::File::open(&path).map_err(|source| RobomimicError::Open {
            file: path.clone(),
            source,
        })?;
        let plausible = plausible_bytes(std::fs::metadata(&path).map_or(u64::MAX, |m| m.len()));
        let limit = DEFAULT_MAX_DATASET_BYTES.min(plausible);
        let root = At {
            file: &path,
            group: "/",
            key: "data",
        };
        if child_kind(&file, "data") != Some(LocationType::Group) {
            return Err(RobomimicError::MissingGroup {
                file: path,
                group: "data".into(),
            });
        }
        let data = file.group("data").map_err(|e| root.hdf5(e))?;

        let at = At {
            file: &path,
            group: "data",
            key: "env_args",
        };
        if !has_attr(&data, at)? {
            return Err(RobomimicError::MissingAttr {
                file: path.clone(),
                group: "data".into(),
                key: "env_args".into(),
            });
        }
        let attr = data.attr("env_args").map_err(|e| at.hdf5(e))?;
        let json = read_one_string(&attr, at, limit)?;
        let env_args: EnvArgs =
            serde_json::from_str(&json).map_err(|source| RobomimicError::EnvArgsJson {
                file: path.clone(),
                group: "data".into(),
                key: "env_args".into(),
                source,
            })?;
        let total_attr = read_count_attr(
            &data,
            At {
                file: &path,
                group: "data",
                key: "total",
            },
        )?;

        let mut demos = Vec::new();
        for name in member_names(&data, root)? {
            if child_kind(&data, &name) == Some(LocationType::Group) {
                demos.push(name);
            }
        }
        demos.sort_by(|a, b| demo_sort_key(a).cmp(&demo_sort_key(b)));

        let mut masks = BTreeMap::new();
        if child_kind(&file, "mask") == Some(LocationType::Group) {
            let at = At {
                file: &path,
                group: "/",
                key: "mask",
            };
            let mask = file.group("mask").map_err(|e| at.hdf5(e))?;
            for name in member_names(&mask, at)? {
                if child_kind(&mask, &name) != Some(LocationType::Dataset) {
                    continue;
                }
                let at = At {
                    file: &path,
                    group: "mask",
                    key: &name,
                };
                let ds = mask.dataset(&name).map_err(|e| at.hdf5(e))?;
                let mut listed = Vec::new();
                for bytes in read_string_bytes(&ds, at, limit)? {
                    let demo = utf8(bytes, at)?;
                    if !demos.contains(&demo) {
                        return Err(RobomimicError::MaskUnknownDemo {
                            file: path.clone(),
                            mask: name,
                            demo,
                        });
                    }
                    listed.push(demo);
                }
                masks.insert(name, listed);
            }
        }
        Ok(Self {
            path,
            file,
            env_args,
            total_attr,
            demos,
            masks,
            max_dataset_bytes: limit,
            plausible_bytes: plausible,
        })
    }

    /// Refuses, from now on, any dataset declaring more than `limit` bytes in memory (and, whatever
    /// the limit, more than the file could hold: [`MAX_EXPANSION`]).
    pub fn set_max_dataset_bytes(&mut self, limit: u64) {
        self.max_dataset_bytes = limit.min(self.plausible_bytes);
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn env_args(&self) -> &EnvArgs {
        &self.env_args
    }

    /// The `total` attribute of `data`, when present.
    pub fn total_attr(&self) -> Option<u64> {
        self.total_attr
    }

    /// The demo groups of `data`, sorted as robomimic sorts them (`demo_2` before `demo_10`).
    pub fn demos(&self) -> &[String] {
        &self.demos
    }

    /// `mask/<name>`: the demos of a filter key such as `train` or `valid`, in stored order.
    pub fn mask(&self, name: &str) -> Option<&[String]> {
        self.masks.get(name).map(Vec::as_slice)
    }

    /// Every mask, by name.
    pub fn masks(&self) -> &BTreeMap<String, Vec<String>> {
        &self.masks
    }

    fn demo_group(&self, demo: &str) -> Result<(Group, String)> {
        if !self.demos.iter().any(|d| d == demo) {
            return Err(RobomimicError::NoSuchDemo {
                file: self.path.clone(),
                demo: demo.to_owned(),
            });
        }
        let group = format!("data/{demo}");
        let at = At {
            file: &self.path,
            group: "data",
            key: demo,
        };
        let g = self.file.group(&group).map_err(|e| at.hdf5(e))?;
        Ok((g, group))
    }

    /// The `num_samples` attribute of `demo` (required).
    pub fn num_samples(&self, demo: &str) -> Result<usize> {
        let (g, group) = self.demo_group(demo)?;
        self.num_samples_of(&g, &group)
    }

    fn num_samples_of(&self, g: &Group, group: &str) -> Result<usize> {
        let at = At {
            file: &self.path,
            group,
            key: "num_samples",
        };
        let n = read_count_attr(g, at)?.ok_or_else(|| RobomimicError::MissingAttr {
            file: self.path.clone(),
            group: group.to_owned(),
            key: "num_samples".into(),
        })?;
        usize::try_from(n).map_err(|_| at.bad(format!("{n} does not fit in memory")))
    }

    /// Metadata of one dataset: how it is read, its file type name and its shape.
    fn dataset_meta(
        &self,
        g: &Group,
        group: &str,
        key: &str,
    ) -> Result<(Stored, String, Vec<usize>)> {
        let at = At {
            file: &self.path,
            group,
            key,
        };
        let ds = g.dataset(key).map_err(|e| at.hdf5(e))?;
        let desc = ds
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| at.hdf5(e))?;
        let stored = classify(&desc).ok_or_else(|| at.unsupported(numpy_name(&desc)))?;
        let shape = ds.get_shape().map_err(|e| at.hdf5(e))?;
        Ok((stored, numpy_name(&desc), shape))
    }

    /// Checks the rank of `group/key` (a demo's own dataset when `top`, else an observation)
    /// and its first axis against `num_samples`.
    fn check_shape(
        &self,
        group: &str,
        key: &str,
        top: bool,
        shape: &[usize],
        num_samples: usize,
    ) -> Result<()> {
        let at = At {
            file: &self.path,
            group,
            key,
        };
        let (ok, expected) = match key {
            "actions" | "actions_abs" | "states" if top => {
                (shape.len() == 2, "rank 2, (num_samples, dim)")
            }
            "rewards" | "dones" if top => (
                shape.len() == 1 || (shape.len() == 2 && shape.get(1) == Some(&1)),
                "rank 1, (num_samples,)",
            ),
            _ => (!shape.is_empty(), "rank >= 1, (num_samples, ...)"),
        };
        if !ok {
            return Err(at.wrong_rank(shape, expected));
        }
        let rows = shape.first().copied().unwrap_or(0);
        if rows != num_samples {
            return Err(at.length(
                rows,
                num_samples,
                &format!("`{group}` attribute num_samples"),
            ));
        }
        Ok(())
    }

    /// Reads `group/key` whole, after checking its declared size against the limit.
    fn read_array(&self, g: &Group, group: &str, key: &str) -> Result<Array> {
        let at = At {
            file: &self.path,
            group,
            key,
        };
        let (stored, _, shape) = self.dataset_meta(g, group, key)?;
        let numel = shape_numel(&shape);
        let bytes = match numel {
            Some(n) => (n as u64).saturating_mul(stored.dtype().itemsize() as u64),
            None => u64::MAX,
        };
        if bytes > self.max_dataset_bytes || numel.is_none() {
            return Err(RobomimicError::TooLarge {
                file: self.path.clone(),
                group: group.to_owned(),
                key: key.to_owned(),
                bytes,
                limit: self.max_dataset_bytes,
            });
        }
        let ds = g.dataset(key).map_err(|e| at.hdf5(e))?;
        let data = match stored {
            Stored::F32 => ArrayData::F32(ds.read_raw::<f32>().map_err(|e| at.hdf5(e))?),
            Stored::F64 => ArrayData::F64(ds.read_raw::<f64>().map_err(|e| at.hdf5(e))?),
            Stored::U8 => ArrayData::U8(ds.read_raw::<u8>().map_err(|e| at.hdf5(e))?),
            Stored::Int => ArrayData::I64(ds.read_raw::<i64>().map_err(|e| at.hdf5(e))?),
            Stored::U64 => ArrayData::I64(
                ds.read_raw::<u64>()
                    .map_err(|e| at.hdf5(e))?
                    .into_iter()
                    .map(|v| {
                        i64::try_from(v).map_err(|_| at.bad(format!("{v} does not fit in int64")))
                    })
                    .collect::<Result<Vec<i64>>>()?,
            ),
            Stored::Bool => ArrayData::I64(
                ds.read_raw::<bool>()
                    .map_err(|e| at.hdf5(e))?
                    .into_iter()
                    .map(i64::from)
                    .collect(),
            ),
        };
        Array::new(shape, data).map_err(|e| at.bad(e.to_string()))
    }

    /// `(canonical key, stored key)` of the datasets of `demo/<part>` (`obs` or `next_obs`); empty
    /// when the group is absent.
    fn obs_names(&self, g: &Group, group: &str, part: &str) -> Result<Vec<(String, String)>> {
        if child_kind(g, part) != Some(LocationType::Group) {
            return Ok(Vec::new());
        }
        let at = At {
            file: &self.path,
            group,
            key: part,
        };
        let og = g.group(part).map_err(|e| at.hdf5(e))?;
        let names = member_names(&og, at)?;
        let has_object = names.iter().any(|n| n == "object");
        let mut out = Vec::new();
        for name in names {
            if child_kind(&og, &name) != Some(LocationType::Dataset) {
                continue;
            }
            let canonical = if has_object {
                name.clone()
            } else {
                canonical_obs_key(&name).to_owned()
            };
            out.push((canonical, name));
        }
        out.sort();
        Ok(out)
    }

    /// Reads all of `demo`: [`RobomimicFile::read_demo_with`] with [`DemoRead::default`].
    pub fn read_demo(&self, demo: &str) -> Result<Demo> {
        self.read_demo_with(demo, &DemoRead::default())
    }

    /// Reads `demo` (`demo_N`), checking every array's rank and its length against
    /// `num_samples`.
    pub fn read_demo_with(&self, demo: &str, what: &DemoRead) -> Result<Demo> {
        let (g, group) = self.demo_group(demo)?;
        let num_samples = self.num_samples_of(&g, &group)?;
        let model_file = {
            let at = At {
                file: &self.path,
                group: &group,
                key: "model_file",
            };
            if has_attr(&g, at)? {
                let attr = g.attr("model_file").map_err(|e| at.hdf5(e))?;
                Some(read_one_string(&attr, at, self.max_dataset_bytes)?)
            } else {
                None
            }
        };

        let read_top = |key: &str| -> Result<Option<Array>> {
            match child_kind(&g, key) {
                Some(LocationType::Dataset) => {
                    let (_, _, shape) = self.dataset_meta(&g, &group, key)?;
                    self.check_shape(&group, key, true, &shape, num_samples)?;
                    self.read_array(&g, &group, key).map(Some)
                }
                _ => Ok(None),
            }
        };
        let actions = read_top("actions")?.ok_or_else(|| RobomimicError::MissingDataset {
            file: self.path.clone(),
            group: group.clone(),
            key: "actions".into(),
        })?;
        let actions_abs = read_top("actions_abs")?;
        let rewards = read_top("rewards")?;
        let dones = read_top("dones")?;
        let states = if what.states {
            read_top("states")?
        } else {
            None
        };

        let read_part = |part: &str, required: bool| -> Result<BTreeMap<String, Array>> {
            let names = self.obs_names(&g, &group, part)?;
            let part_group = format!("{group}/{part}");
            let wanted: Vec<(String, String)> = match &what.obs_keys {
                None => names,
                Some(keys) => {
                    let mut out = Vec::new();
                    for key in keys {
                        let key = canonical_obs_key(key);
                        match names.iter().find(|(c, _)| c == key) {
                            Some(found) => out.push(found.clone()),
                            None if required => {
                                return Err(RobomimicError::MissingDataset {
                                    file: self.path.clone(),
                                    group: part_group,
                                    key: key.to_owned(),
                                })
                            }
                            None => {}
                        }
                    }
                    out
                }
            };
            let mut out = BTreeMap::new();
            if wanted.is_empty() {
                return Ok(out);
            }
            let at = At {
                file: &self.path,
                group: &group,
                key: part,
            };
            let og = g.group(part).map_err(|e| at.hdf5(e))?;
            for (canonical, stored) in wanted {
                let (_, _, shape) = self.dataset_meta(&og, &part_group, &stored)?;
                self.check_shape(&part_group, &stored, false, &shape, num_samples)?;
                out.insert(canonical, self.read_array(&og, &part_group, &stored)?);
            }
            Ok(out)
        };
        let obs = read_part("obs", true)?;
        let next_obs = if what.next_obs {
            read_part("next_obs", false)?
        } else {
            BTreeMap::new()
        };

        Ok(Demo {
            name: demo.to_owned(),
            num_samples,
            model_file,
            actions,
            actions_abs,
            rewards,
            dones,
            states,
            obs,
            next_obs,
        })
    }

    /// A summary from the metadata of every demo (no array is read): per key its dtype, the
    /// shape of one step and how many demos have it. Checks every demo as
    /// [`RobomimicFile::read_demo`] would (ranks, lengths against `num_samples`, dtypes), and
    /// that a key has the same dtype and step shape in every demo.
    pub fn info(&self) -> Result<DatasetInfo> {
        // key -> (info, first demo that had it)
        let mut keys: BTreeMap<String, (KeyInfo, String)> = BTreeMap::new();
        let mut num_samples = Vec::with_capacity(self.demos.len());
        for demo in &self.demos {
            let (g, group) = self.demo_group(demo)?;
            let n = self.num_samples_of(&g, &group)?;
            num_samples.push(n);
            if child_kind(&g, "actions") != Some(LocationType::Dataset) {
                return Err(RobomimicError::MissingDataset {
                    file: self.path.clone(),
                    group,
                    key: "actions".into(),
                });
            }
            let mut found: Vec<Found> = Vec::new();
            for key in DEMO_ARRAY_KEYS {
                if child_kind(&g, key) == Some(LocationType::Dataset) {
                    let (stored, name, shape) = self.dataset_meta(&g, &group, key)?;
                    self.check_shape(&group, key, true, &shape, n)?;
                    found.push(Found {
                        key: key.to_owned(),
                        stored_key: None,
                        stored,
                        stored_dtype: name,
                        shape,
                    });
                }
            }
            for part in ["obs", "next_obs"] {
                let part_group = format!("{group}/{part}");
                let names = self.obs_names(&g, &group, part)?;
                if names.is_empty() {
                    continue;
                }
                let at = At {
                    file: &self.path,
                    group: &group,
                    key: part,
                };
                let og = g.group(part).map_err(|e| at.hdf5(e))?;
                for (canonical, stored_key) in names {
                    let (stored, name, shape) = self.dataset_meta(&og, &part_group, &stored_key)?;
                    self.check_shape(&part_group, &stored_key, false, &shape, n)?;
                    let renamed = (canonical != stored_key).then(|| format!("{part}/{stored_key}"));
                    found.push(Found {
                        key: format!("{part}/{canonical}"),
                        stored_key: renamed,
                        stored,
                        stored_dtype: name,
                        shape,
                    });
                }
            }
            for Found {
                key,
                stored_key,
                stored,
                stored_dtype,
                shape,
            } in found
            {
                let step_shape = shape.get(1..).unwrap_or(&[]).to_vec();
                match keys.get_mut(&key) {
                    Some((info, first_demo)) => {
                        if info.dtype != stored.dtype() || info.step_shape != step_shape {
                            let detail = format!(
                                "{} {:?} in `{first_demo}` but {} {:?} in `{demo}`",
                                info.dtype,
                                info.step_shape,
                                stored.dtype(),
                                step_shape
                            );
                            return Err(RobomimicError::InconsistentKey {
                                file: self.path.clone(),
                                key,
                                detail,
                            });
                        }
                        info.demos += 1;
                    }
                    None => {
                        let info = KeyInfo {
                            key: key.clone(),
                            stored_key,
                            dtype: stored.dtype(),
                            stored_dtype,
                            step_shape,
                            demos: 1,
                        };
                        keys.insert(key, (info, demo.clone()));
                    }
                }
            }
        }
        Ok(DatasetInfo {
            file: self.path.clone(),
            env_args: self.env_args.clone(),
            demos: self.demos.clone(),
            total_samples: num_samples.iter().map(|&n| n as u64).sum(),
            num_samples,
            total_attr: self.total_attr,
            masks: self.masks.clone(),
            keys: keys.into_values().map(|(info, _)| info).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demos_sort_numerically_then_by_name() {
        let mut names = vec!["demo_10", "demo_2", "extra", "demo_1", "demo_x"];
        names.sort_by(|a, b| demo_sort_key(a).cmp(&demo_sort_key(b)));
        assert_eq!(names, ["demo_1", "demo_2", "demo_10", "demo_x", "extra"]);
    }

    #[test]
    fn object_state_is_object() {
        assert_eq!(canonical_obs_key("object-state"), "object");
        assert_eq!(canonical_obs_key("robot0_eef_pos"), "robot0_eef_pos");
    }
}
