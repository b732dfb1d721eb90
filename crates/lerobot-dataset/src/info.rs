//! `meta/info.json`: the dataset's version, fps, path templates and features, in file order.
use std::path::Path;

use serde::de::{MapAccess, Visitor};
use serde::{Deserialize, Deserializer};

use crate::error::{DatasetError, Result};

/// One feature of `info.json`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct FeatureInfo {
    /// `float32`, `int64`, `bool`, `video`, `image`, `string`, …
    pub dtype: String,
    /// The shape of one frame's value ((D,), or (H, W, C) for cameras).
    pub shape: Vec<usize>,
    /// Names of the dimensions or channels, as written (free-form).
    #[serde(default)]
    pub names: serde_json::Value,
}

impl FeatureInfo {
    /// Whether the feature is stored as video (in `videos/`, not in the parquet files).
    pub fn is_video(&self) -> bool {
        self.dtype == "video"
    }
}

/// Features in the order `info.json` lists them (the order LeRobot builds its condition in).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Features(pub Vec<(String, FeatureInfo)>);

impl Features {
    /// The feature named `key`.
    pub fn get(&self, key: &str) -> Option<&FeatureInfo> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, f)| f)
    }

    /// All features, in file order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &FeatureInfo)> {
        self.0.iter().map(|(k, f)| (k.as_str(), f))
    }
}

impl<'de> Deserialize<'de> for Features {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Ordered;
        impl<'de> Visitor<'de> for Ordered {
            type Value = Features;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a map of feature name to {dtype, shape, names}")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> std::result::Result<Features, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = map.next_entry::<String, FeatureInfo>()? {
                    out.push((k, v));
                }
                Ok(Features(out))
            }
        }
        d.deserialize_map(Ordered)
    }
}

/// What `meta/info.json` holds that reading needs.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Info {
    /// `v3.0`, `v2.1`, …
    pub codebase_version: String,
    pub fps: f64,
    pub total_episodes: usize,
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    /// Episodes per chunk folder (v2.1 places episode e in chunk e / chunks_size; default 1000).
    #[serde(default)]
    pub chunks_size: Option<usize>,
    /// `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet` (v3.0), or
    /// `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet` (v2.1).
    pub data_path: String,
    /// `videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4` (v3.0) or
    /// `videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4` (v2.1), when
    /// there are videos.
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: Features,
}

impl Info {
    /// Whether the layout is v2.x: one data file and one video per episode, episodes and stats
    /// in JSON lines.
    pub fn is_v2(&self) -> bool {
        self.codebase_version.starts_with("v2")
    }

    /// Reads and parses `root/meta/info.json`.
    pub fn read(root: &Path) -> Result<Self> {
        let path = root.join("meta").join("info.json");
        let text = std::fs::read_to_string(&path).map_err(|source| DatasetError::Io { path: path.clone(), source })?;
        serde_json::from_str(&text).map_err(|e| DatasetError::Format { path, msg: format!("not a LeRobot info.json: {e}") })
    }

    /// The path of data file (`chunk`, `file`) relative to the root, from the `data_path` template.
    pub fn data_file(&self, chunk: i64, file: i64) -> String {
        fill_template(&self.data_path, chunk, file, None)
    }

    /// The video file of `key` at (`chunk`, `file`), from the `video_path` template.
    pub fn video_file(&self, key: &str, chunk: i64, file: i64) -> Option<String> {
        self.video_path.as_ref().map(|t| fill_template(t, chunk, file, Some(key)))
    }
}

/// Python's `str.format` for LeRobot's path templates: `{chunk_index:03d}`, `{file_index:03d}`,
/// `{video_key}` (and v2.1's `{episode_chunk:03d}`, `{episode_index:06d}`).
fn fill_template(template: &str, chunk: i64, file: i64, video_key: Option<&str>) -> String {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        // At most 20 digits (an i64's): a width read from the file, beyond what `format!` takes
        // (u16), once panicked here (found by the fuzzer).
        let width = spec.trim_end_matches('d').trim_start_matches('0').parse::<usize>().unwrap_or(0).min(20);
        match name {
            "chunk_index" | "episode_chunk" => out.push_str(&format!("{chunk:0width$}")),
            "file_index" | "episode_index" => out.push_str(&format!("{file:0width$}")),
            "video_key" => out.push_str(video_key.unwrap_or("")),
            _ => out.push_str(&rest[open..open + close + 1]),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_like_python_format() {
        assert_eq!(fill_template("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", 0, 12, None), "data/chunk-000/file-012.parquet");
        assert_eq!(
            fill_template("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", 1, 2, Some("observation.image")),
            "videos/observation.image/chunk-001/file-002.mp4"
        );
        assert_eq!(fill_template("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet", 0, 7, None), "data/chunk-000/episode_000007.parquet");
    }

    #[test]
    fn features_keep_file_order() {
        let text = r#"{"b": {"dtype": "float32", "shape": [2]}, "a": {"dtype": "video", "shape": [96, 96, 3], "names": ["h", "w", "c"]}}"#;
        let f: Features = serde_json::from_str(text).unwrap();
        assert_eq!(f.0.iter().map(|(k, _)| k.as_str()).collect::<Vec<_>>(), ["b", "a"]);
        assert!(f.get("a").unwrap().is_video());
    }
}
