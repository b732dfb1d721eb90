//! diffpolicy-torch-ckpt: PyTorch checkpoints (`torch.save` zip archives) read without running
//! any code.
//!
//! `torch.load(..., weights_only=False)`, which diffusion_policy's `.ckpt` files need in Python
//! (they hold an OmegaConf config and dill pickles), imports and calls whatever globals the file
//! names: loading a stranger's checkpoint runs the stranger's code. This crate reads the same
//! files with a restricted unpickler ([`pickle`]): every global is checked against an explicit
//! allow-list and given a meaning of our own (tensors, dicts, OmegaConf containers as plain
//! data); anything else is refused by module and name, and nothing is ever called. The tensors
//! are then read from the archive's storages ([`archive`]), their views checked against the
//! storages' sizes.
//!
//! ```no_run
//! let mut ck = diffpolicy_torch_ckpt::TorchCheckpoint::open("latest.ckpt".as_ref())?;
//! let cfg = ck.root().get("cfg");
//! # Ok::<(), diffpolicy_torch_ckpt::Error>(())
//! ```
pub mod archive;
pub mod error;
pub mod pickle;
pub mod value;

use std::path::Path;

pub use archive::{Archive, TensorData};
pub use error::{Error, Result};
pub use pickle::unpickle;
pub use value::{Dtype, Object, StorageRef, TensorRef, Value};

/// An opened checkpoint: its unpickled object and the archive its tensors are read from.
pub struct TorchCheckpoint {
    archive: Archive,
    root: Value,
}

impl TorchCheckpoint {
    /// Opens and unpickles `path` (no tensor data is read yet).
    ///
    /// # Errors
    /// Not a torch.save archive, a malformed pickle, or a global outside the allow-list.
    pub fn open(path: &Path) -> Result<Self> {
        let mut archive = Archive::open(path)?;
        let bytes = archive.pickle_bytes()?;
        let root = unpickle(&bytes, &format!("{} (data.pkl)", path.display()))?;
        Ok(Self { archive, root })
    }

    /// The unpickled object.
    pub fn root(&self) -> &Value {
        &self.root
    }

    /// Reads one tensor of the object.
    pub fn tensor(&mut self, t: &TensorRef) -> Result<TensorData> {
        self.archive.tensor(t)
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        self.archive.path()
    }
}
