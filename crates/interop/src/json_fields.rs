//! One reader for the fields of the reference formats' JSON configs (LeRobot's `config.json`,
//! diffusion_policy's converted cfg), with one rule for every field:
//!
//! - absent: the field takes its default (or, for a required field, the error says it is
//!   missing);
//! - present: it must hold a value of the expected type (`null` only where the field itself is
//!   optional, such as a crop that may be off), else the error names the file and the field,
//!   with the value it found. Nothing falls back to a default silently.
use std::path::Path;

use serde_json::{Map, Value};

use super::InteropError;

/// Typed fields of one JSON object; `prefix` (e.g. `policy.`) is put before every field name in
/// errors, so they name the dotted path in the file.
pub struct Fields<'a> {
    path: &'a Path,
    obj: &'a Map<String, Value>,
    prefix: &'a str,
}

impl<'a> Fields<'a> {
    /// The fields of `obj`, found in the file `path` under `prefix`.
    pub fn new(path: &'a Path, obj: &'a Map<String, Value>, prefix: &'a str) -> Self {
        Self { path, obj, prefix }
    }

    /// The object's keys.
    pub fn keys(&self) -> impl Iterator<Item = &String> {
        self.obj.keys()
    }

    /// An error about `field` (named with the prefix).
    pub fn unsupported(&self, field: &str, reason: impl Into<String>) -> InteropError {
        InteropError::Unsupported { path: self.path.to_path_buf(), field: format!("{}{field}", self.prefix), reason: reason.into() }
    }

    /// The field's value, or `default` when absent; `want` describes the expected type.
    pub fn get<T: serde::de::DeserializeOwned>(&self, field: &str, default: T, want: &str) -> Result<T, InteropError> {
        match self.obj.get(field) {
            None => Ok(default),
            Some(v) => serde_json::from_value(v.clone()).map_err(|_| self.unsupported(field, format!("{v} is not {want}"))),
        }
    }

    /// The field's value; an error when it is absent.
    pub fn required<T: serde::de::DeserializeOwned>(&self, field: &str, want: &str) -> Result<T, InteropError> {
        match self.obj.get(field) {
            None => Err(self.unsupported(field, format!("is missing (expected {want})"))),
            Some(v) => serde_json::from_value(v.clone()).map_err(|_| self.unsupported(field, format!("{v} is not {want}"))),
        }
    }

    /// The field must hold one of `allowed` (or be absent, meaning the first).
    pub fn only(&self, field: &str, allowed: &[Value]) -> Result<(), InteropError> {
        match self.obj.get(field) {
            Some(v) if !allowed.contains(v) => {
                let list: Vec<String> = allowed.iter().map(|a| a.to_string()).collect();
                Err(self.unsupported(field, format!("{v} is not supported (supported: {})", list.join(", "))))
            }
            _ => Ok(()),
        }
    }

    /// A positive integer, `default` when absent.
    pub fn positive(&self, field: &str, default: i64) -> Result<i64, InteropError> {
        self.check_positive(field, self.get(field, default, "an integer")?)
    }

    /// A positive integer that must be present.
    pub fn required_positive(&self, field: &str) -> Result<i64, InteropError> {
        self.check_positive(field, self.required(field, "a positive integer")?)
    }

    fn check_positive(&self, field: &str, v: i64) -> Result<i64, InteropError> {
        if v <= 0 {
            return Err(self.unsupported(field, format!("must be positive, got {v}")));
        }
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obj(v: Value) -> Map<String, Value> {
        v.as_object().cloned().unwrap_or_default()
    }

    #[test]
    fn absent_takes_the_default_and_a_bad_value_names_the_field() {
        let o = obj(serde_json::json!({"flag": 1, "n": 3, "neg": -2, "crop": null, "none": null}));
        let f = Fields::new(Path::new("cfg.json"), &o, "policy.");
        assert!(f.get("missing", true, "a boolean").unwrap());
        let e = f.get("flag", false, "a boolean").unwrap_err().to_string();
        assert!(e.contains("cfg.json") && e.contains("policy.flag") && e.contains("not a boolean"), "{e}");
        assert!(f.get::<bool>("none", true, "a boolean").is_err(), "null is not a boolean");
        assert_eq!(f.get::<Option<[i64; 2]>>("crop", Some([84, 84]), "null or [h, w]").unwrap(), None, "null is a value where the field is optional");
        assert_eq!(f.positive("n", 1).unwrap(), 3);
        assert_eq!(f.positive("absent", 7).unwrap(), 7);
        assert!(f.positive("neg", 1).unwrap_err().to_string().contains("policy.neg"));
        assert!(f.required_positive("absent").unwrap_err().to_string().contains("missing"));
        assert!(f.only("flag", &[Value::from(2)]).is_err() && f.only("absent", &[Value::from(2)]).is_ok());
    }
}
