//! [`ServeConfig`]: what `diffpolicy serve` is started with.
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// The server's settings; [`Default`] holds the documented defaults.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// A diffpolicy `.safetensors` checkpoint, a LeRobot `pretrained_model/` directory or a
    /// diffusion_policy `.ckpt`.
    pub checkpoint: PathBuf,
    /// Where to listen (port 0 picks a free port; the bound address is logged and printed).
    pub listen: SocketAddr,
    /// Denoising steps per chunk (default: the checkpoint's).
    pub num_inference_steps: Option<usize>,
    /// A named inference setting for diffpolicy checkpoints (`ddim-10`, `cm-1`, …).
    pub sampler: Option<String>,
    /// The most requests one network call serves.
    pub max_batch: usize,
    /// How long the model thread waits for requests that are already being received before it
    /// runs a partial batch. A lone client is never delayed.
    pub batch_wait: Duration,
    /// Requests waiting for the model beyond this are refused with RESOURCE_EXHAUSTED.
    pub max_queue: usize,
    /// Sessions beyond this are refused (idle sessions are evicted first).
    pub max_sessions: usize,
    /// Sessions unused this long may be evicted to make room.
    pub session_idle: Duration,
    /// The largest request message decoded, in bytes (OUT_OF_RANGE beyond).
    pub max_message_bytes: usize,
    /// ACT-style temporal ensembling of overlapping chunks: `Some(coeff)` predicts a chunk at
    /// every step and averages the overlapping predictions of the current step with weights
    /// exp(−coeff·i), i = 0 for the oldest (ACT's 0.01). Off (`None`) by default.
    pub temporal_ensemble: Option<f64>,
    /// The execution of sessions whose `Reset` names none (`--execution`, `--delay-steps`;
    /// [`crate::session`]): sync with no delay by default.
    pub execution: diffpolicy_policy::policy::Execution,
    /// Seeds the noise of requests that bring no seed of their own.
    pub seed: u64,
    /// libtorch intra-op threads (default: libtorch's).
    pub threads: Option<usize>,
    /// The engine of diffpolicy checkpoints (default: tch).
    pub runtime: diffpolicy_policy::policy::RuntimeSelection,
    /// Clients and their bearer tokens ([`crate::auth`]); none: no authentication.
    pub auth_token_file: Option<PathBuf>,
    /// TLS (PEM certificate chain and private key); none: plain TCP.
    pub tls: Option<TlsFiles>,
}

/// The server's TLS identity.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl ServeConfig {
    /// Checks the settings that have a valid range, naming the flag of the one that is out of it.
    pub fn validate(&self) -> anyhow::Result<()> {
        for (flag, v) in [("--max-batch", self.max_batch), ("--max-queue", self.max_queue), ("--max-sessions", self.max_sessions), ("--max-message-bytes", self.max_message_bytes)] {
            anyhow::ensure!(v >= 1, "{flag} {v}: must be at least 1");
        }
        if let Some(c) = self.temporal_ensemble {
            anyhow::ensure!(c.is_finite() && c >= 0.0, "--temporal-ensemble {c}: must be a finite coefficient >= 0 (ACT uses 0.01)");
        }
        if let Some(n) = self.num_inference_steps {
            anyhow::ensure!(n >= 1, "--steps {n}: must be at least 1");
        }
        if let Some(n) = self.threads {
            anyhow::ensure!(n >= 1, "--threads {n}: must be at least 1");
        }
        Ok(())
    }
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            checkpoint: PathBuf::new(),
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            num_inference_steps: None,
            sampler: None,
            max_batch: 32,
            batch_wait: Duration::from_millis(2),
            max_queue: 256,
            max_sessions: 1024,
            session_idle: Duration::from_secs(600),
            max_message_bytes: 4 << 20,
            temporal_ensemble: None,
            execution: diffpolicy_policy::policy::Execution::default(),
            seed: 0,
            threads: None,
            runtime: diffpolicy_policy::policy::RuntimeSelection { runtime: diffpolicy_policy::policy::Runtime::Tch, ..Default::default() },
            auth_token_file: None,
            tls: None,
        }
    }
}
