//! torch.save's zip container (PyTorch ≥ 1.6): `<name>/data.pkl` (the pickled object, storages
//! as persistent ids), `<name>/data/<key>` (each storage's raw little-endian bytes),
//! `<name>/byteorder`, `<name>/version`. Entries are stored, not compressed, as torch writes
//! them; a compressed entry, or one larger than the file, is refused (no decompression bomb).
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use zip::{CompressionMethod, ZipArchive};

use crate::error::{Error, Result};
use crate::value::{Dtype, TensorRef};

/// A tensor read out of the archive: contiguous, row-major, little-endian.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorData {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// shape.product() · dtype.size() bytes.
    pub data: Vec<u8>,
}

/// An open torch.save archive.
pub struct Archive {
    zip: ZipArchive<File>,
    path: PathBuf,
    /// `<name>/`, the folder every entry is in.
    prefix: String,
    file_len: u64,
}

impl Archive {
    /// Opens `path` and finds its `data.pkl`.
    ///
    /// # Errors
    /// Not a zip file (torch's legacy non-zip format included), no `data.pkl`, or a big-endian
    /// archive.
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
        let file_len = file.metadata().map_err(|source| Error::Io { path: path.to_path_buf(), source })?.len();
        let bad = |msg: String| Error::Archive { path: path.to_path_buf(), msg };
        let zip = ZipArchive::new(file).map_err(|e| bad(format!("not a torch.save zip archive ({e}); checkpoints saved before PyTorch 1.6 (the legacy format) are not read")))?;
        let pkl: Vec<String> = zip.file_names().filter_map(|n| n.ok().map(|n| n.into_owned())).filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1).collect();
        let prefix = match pkl.as_slice() {
            [one] => one.trim_end_matches("data.pkl").to_string(),
            [] => return Err(bad("no `<name>/data.pkl` entry: not a torch.save archive".into())),
            _ => return Err(bad(format!("{} `data.pkl` entries: {pkl:?}", pkl.len()))),
        };
        let mut a = Self { zip, path: path.to_path_buf(), prefix, file_len };
        if let Some(order) = a.entry("byteorder", 16)? {
            if order != b"little" {
                return Err(a.bad(format!("byteorder is {:?}; only little-endian archives are read", String::from_utf8_lossy(&order))));
            }
        }
        Ok(a)
    }

    fn bad(&self, msg: String) -> Error {
        Error::Archive { path: self.path.clone(), msg }
    }

    /// The bytes of entry `<name>/<rel>` (None if absent), at most `limit` bytes.
    fn entry(&mut self, rel: &str, limit: u64) -> Result<Option<Vec<u8>>> {
        let name = format!("{}{rel}", self.prefix);
        let limit = limit.min(self.file_len);
        let mut f = match self.zip.by_name(&name) {
            Ok(f) => f,
            Err(zip::result::ZipError::FileNotFound) => return Ok(None),
            Err(e) => return Err(Error::Archive { path: self.path.clone(), msg: format!("entry `{name}`: {e}") }),
        };
        if f.compression() != CompressionMethod::Stored {
            return Err(Error::Archive { path: self.path.clone(), msg: format!("entry `{name}` is compressed ({:?}); torch.save stores its entries", f.compression()) });
        }
        if f.size() > limit {
            return Err(Error::Archive { path: self.path.clone(), msg: format!("entry `{name}` claims {} bytes, more than {limit}", f.size()) });
        }
        let mut buf = Vec::with_capacity(f.size() as usize);
        f.read_to_end(&mut buf).map_err(|e| Error::Archive { path: self.path.clone(), msg: format!("entry `{name}`: {e}") })?;
        Ok(Some(buf))
    }

    /// The pickled object's bytes (`data.pkl`).
    pub fn pickle_bytes(&mut self) -> Result<Vec<u8>> {
        let b = self.entry("data.pkl", u64::MAX)?;
        b.ok_or_else(|| self.bad("`data.pkl` vanished".into()))
    }

    /// The archive's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Reads tensor `t` out of its storage, contiguous.
    ///
    /// # Errors
    /// A missing storage, one whose size is not `numel` elements, or a view (offset, shape,
    /// strides) that reaches outside it.
    pub fn tensor(&mut self, t: &TensorRef) -> Result<TensorData> {
        let key = t.storage.key.clone();
        let tensor_err = |path: &Path, msg: String| Error::Tensor { path: path.to_path_buf(), key: key.clone(), msg };
        let elem = t.storage.dtype.size();
        let want = t.storage.numel.checked_mul(elem).ok_or_else(|| tensor_err(&self.path, format!("numel {} overflows", t.storage.numel)))?;
        let bytes = self.entry(&format!("data/{key}"), want as u64)?.ok_or_else(|| tensor_err(&self.path, "its `data/<key>` entry is missing".into()))?;
        if bytes.len() != want {
            return Err(tensor_err(&self.path, format!("{} bytes, expected numel {} x {elem}", bytes.len(), t.storage.numel)));
        }
        let overflow = || tensor_err(&self.path, format!("shape {:?} / stride {:?} overflow", t.shape, t.stride));
        let n = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or_else(overflow)?;
        let mut data = Vec::with_capacity(n.checked_mul(elem).ok_or_else(overflow)?);
        if n > 0 {
            let last = t.shape.iter().zip(&t.stride).try_fold(t.offset, |a, (&d, &s)| (d - 1).checked_mul(s).and_then(|x| a.checked_add(x))).ok_or_else(overflow)?;
            if last >= t.storage.numel {
                return Err(tensor_err(&self.path, format!("the view (offset {}, shape {:?}, stride {:?}) reaches element {last} of {}", t.offset, t.shape, t.stride, t.storage.numel)));
            }
            // Row-major strides: one copy. Otherwise element by element.
            let mut contiguous = true;
            let mut expect = 1usize;
            for (&d, &s) in t.shape.iter().zip(&t.stride).rev() {
                if d != 1 && s != expect {
                    contiguous = false;
                }
                expect *= d;
            }
            if contiguous {
                data.extend_from_slice(&bytes[t.offset * elem..(t.offset + n) * elem]);
            } else {
                let mut idx = vec![0usize; t.shape.len()];
                for _ in 0..n {
                    let at = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
                    data.extend_from_slice(&bytes[at * elem..(at + 1) * elem]);
                    for dim in (0..idx.len()).rev() {
                        idx[dim] += 1;
                        if idx[dim] < t.shape[dim] {
                            break;
                        }
                        idx[dim] = 0;
                    }
                }
            }
        }
        Ok(TensorData { dtype: t.storage.dtype, shape: t.shape.clone(), data })
    }
}
