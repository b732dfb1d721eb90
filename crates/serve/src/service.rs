//! The gRPC service (`diffpolicy.v1.PolicyService`) and [`serve`].
use std::collections::BTreeMap;
use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use sha2::{Digest, Sha256};
use tonic::{Request, Response, Status};

use crate::auth::{Client, Gate, Tokens};
use crate::batcher::{Batcher, Loaded};
use crate::config::ServeConfig;
use crate::convert::{f32_tensor, noise_to_f32, observation_to_tensors, window_to_tensors};
use crate::ensemble::TemporalEnsembler;
use crate::proto::policy_service_server::{PolicyService, PolicyServiceServer};
use crate::proto::{
    ActRequest, ActResponse, FeatureInfo, InfoRequest, InfoResponse, PredictChunkRequest, PredictChunkResponse, ResetRequest, ResetResponse,
};
use crate::session::{Mode, Need, Session};
use diffpolicy_policy::policy::{Execution, Strategy};

/// The sessions by client and name: each client's names are its own.
type Sessions = Mutex<BTreeMap<(Client, String), Arc<tokio::sync::Mutex<Session>>>>;

/// The service: the model thread's queue, the sessions and what `Info` says.
pub struct Server {
    cfg: ServeConfig,
    batcher: Batcher,
    loaded: Loaded,
    model_hash: String,
    sessions: Sessions,
    /// The clients (`--auth-token-file`); none: every caller is [`Client::anonymous`].
    tokens: Option<Arc<Tokens>>,
}

/// Counts a request as being received until it is answered (see [`Batcher::in_flight`]).
struct InFlight<'a>(&'a std::sync::atomic::AtomicUsize);

impl<'a> InFlight<'a> {
    fn enter(c: &'a std::sync::atomic::AtomicUsize) -> Self {
        c.fetch_add(1, Ordering::AcqRel);
        Self(c)
    }
}

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Server {
    /// Loads the checkpoint and starts the model thread.
    ///
    /// # Errors
    /// The checkpoint cannot be loaded or hashed.
    pub fn new(cfg: ServeConfig) -> anyhow::Result<Self> {
        let tokens = cfg.auth_token_file.as_deref().map(Tokens::read).transpose()?.map(Arc::new);
        let model_hash = hash_checkpoint(&cfg.checkpoint)?;
        let (batcher, loaded) = Batcher::start(&cfg)?;
        if cfg.temporal_ensemble.is_none() {
            check_execution(&loaded, &cfg.execution).map_err(|(field, msg)| anyhow::anyhow!("--{} {msg}", field.replace('_', "-")))?;
        }
        Ok(Self { cfg, batcher, loaded, model_hash, sessions: Mutex::new(BTreeMap::new()), tokens })
    }

    /// The interceptor that admits callers (see [`crate::auth`]).
    pub fn gate(&self) -> Gate {
        Gate(self.tokens.clone())
    }

    /// The sessions one client may hold: `--max-sessions` shared equally among the token file's
    /// clients (at least one each), so that no client's flood can push out another's sessions.
    pub fn session_share(&self) -> usize {
        let clients = self.tokens.as_ref().map_or(1, |t| t.len().max(1));
        (self.cfg.max_sessions / clients).max(1)
    }

    /// The `Info` answer.
    pub fn info(&self) -> InfoResponse {
        let s = &self.loaded.spec;
        InfoResponse {
            features: s.features.iter().map(|f| FeatureInfo { key: f.key.clone(), shape: f.shape.clone(), dtype: f.dtype.name().into() }).collect(),
            action_shape: vec![s.action_dim],
            n_obs_steps: s.n_obs_steps as u32,
            horizon: s.horizon as u32,
            n_action_steps: s.n_action_steps as u32,
            num_inference_steps: s.num_inference_steps as u32,
            model_hash: self.model_hash.clone(),
            format: s.format.describe().into(),
            policy: s.policy.clone(),
            temporal_ensemble_coeff: self.cfg.temporal_ensemble.unwrap_or(0.0),
            max_batch: self.cfg.max_batch as u32,
            max_message_bytes: self.cfg.max_message_bytes as u64,
            execution: if self.cfg.temporal_ensemble.is_some() { "ensemble".into() } else { self.cfg.execution.strategy.name().into() },
            delay_steps: self.cfg.execution.delay as u32,
        }
    }

    fn session(&self, client: &Client, id: &str) -> Result<Arc<tokio::sync::Mutex<Session>>, Status> {
        let sessions = self.sessions.lock().map_err(|_| Status::internal("session table poisoned"))?;
        sessions.get(&(client.clone(), id.to_string())).cloned().ok_or_else(|| Status::not_found(format!("session: unknown session \"{id}\"; call Reset first")))
    }

    /// A session executing `execution` (a strategy name, `ensemble`, or empty for the server's)
    /// with `delay` control steps (`None`: the server's).
    ///
    /// # Errors
    /// INVALID_ARGUMENT for an unknown name, a delay the horizon cannot hold, or real-time
    /// chunking on a policy whose sampler it cannot guide.
    fn new_session(&self, execution: &str, delay: Option<u32>) -> Result<Session, Status> {
        let s = &self.loaded.spec;
        let tail = s.horizon.saturating_sub(s.first_action_step).max(1);
        let ensemble = |c: f64| Mode::Ensemble(TemporalEnsembler::new(c, tail));
        let delay = delay.map_or(self.cfg.execution.delay, |d| d as usize);
        let mode = match execution {
            "" => match self.cfg.temporal_ensemble {
                Some(c) => ensemble(c),
                None => Mode::Chunks(Execution { delay, ..self.cfg.execution }),
            },
            "ensemble" => ensemble(self.cfg.temporal_ensemble.unwrap_or(ACT_ENSEMBLE_COEFF)),
            name => {
                let strategy = Strategy::parse(name).map_err(|_| {
                    Status::invalid_argument(format!("execution \"{name}\": expected one of {}, ensemble (or empty for the server's)", Strategy::NAMES.join(", ")))
                })?;
                Mode::Chunks(Execution { strategy, delay })
            }
        };
        if let Mode::Chunks(e) = &mode {
            check_execution(&self.loaded, e).map_err(|(field, msg)| Status::invalid_argument(format!("{field} {msg}")))?;
        }
        Ok(Session::new(s.n_obs_steps, s.n_action_steps, mode))
    }

    fn seed(&self, seed: Option<u64>) -> u64 {
        seed.unwrap_or_else(|| self.batcher.fresh_seed())
    }
}

/// ACT's temporal-ensembling coefficient, for `ensemble` sessions of a server started without
/// `--temporal-ensemble`.
pub const ACT_ENSEMBLE_COEFF: f64 = 0.01;

/// Whether the policy can run execution `e`: its delay must leave T_e actions in the horizon
/// after the committed ones, and real-time chunking needs a sampler it can guide. The error
/// names the field (`delay_steps` or `execution`); its message starts with the value.
pub fn check_execution(loaded: &Loaded, e: &Execution) -> Result<(), (&'static str, String)> {
    let s = &loaded.spec;
    let room = Execution::max_delay(s.horizon, s.first_action_step, s.n_action_steps);
    if e.strategy != Strategy::Sync && e.delay > room {
        return Err(("delay_steps", format!("{}: a chunk of horizon {} executes {} actions from index {}, so the delay can be at most {room}", e.delay, s.horizon, s.n_action_steps, s.first_action_step)));
    }
    if matches!(e.strategy, Strategy::Rtc(_)) {
        if let Some(why) = &loaded.continuation_unsupported {
            return Err(("execution", format!("{}: {why}", e.strategy.name())));
        }
    }
    if e.strategy == Strategy::Rtc(diffpolicy_policy::diffusion::GuideMode::Trained) && e.delay > loaded.prefix_trained_delay {
        return Err(("delay_steps", format!("{}: rtc-trained continues prefixes of at most {} steps, as the policy was trained (policy.prefix_conditioning.max_delay)", e.delay, loaded.prefix_trained_delay)));
    }
    Ok(())
}

/// The caller the gate admitted (anonymous where no gate ran, as in-process tests call).
fn client_of<T>(req: &Request<T>) -> Client {
    req.extensions().get::<Client>().cloned().unwrap_or_else(Client::anonymous)
}

/// The longest session name `Reset` accepts, in bytes: names are keys, not payloads (300
/// names of 3 MiB each once raised the server's memory by 0.9 GB).
pub const MAX_SESSION_NAME: usize = 256;

#[tonic::async_trait]
impl PolicyService for Server {
    async fn info(&self, _req: Request<InfoRequest>) -> Result<Response<InfoResponse>, Status> {
        Ok(Response::new(Server::info(self)))
    }

    async fn reset(&self, req: Request<ResetRequest>) -> Result<Response<ResetResponse>, Status> {
        let client = client_of(&req);
        let ResetRequest { session: id, execution, delay_steps } = req.into_inner();
        if id.is_empty() {
            return Err(Status::invalid_argument("session: empty; name the session"));
        }
        if id.len() > MAX_SESSION_NAME {
            return Err(Status::invalid_argument(format!("session: a name of {} bytes; at most {MAX_SESSION_NAME}", id.len())));
        }
        let fresh = self.new_session(&execution, delay_steps)?;
        let share = self.session_share();
        let key = (client.clone(), id);
        let mut sessions = self.sessions.lock().map_err(|_| Status::internal("session table poisoned"))?;
        let held = |sessions: &BTreeMap<(Client, String), _>| sessions.keys().filter(|(c, _)| *c == client).count();
        if !sessions.contains_key(&key) && held(&sessions) >= share {
            // Make room among this client's own sessions: first every one idle for
            // --session-idle, else the least recently used one nobody holds now. A flood of
            // made-up sessions thus pushes out only the flooding client's unused sessions; with
            // tokens, never another client's.
            let idle = self.cfg.session_idle;
            sessions.retain(|(c, _), s| *c != client || s.try_lock().map_or(true, |s| s.last_used.elapsed() < idle));
            if held(&sessions) >= share {
                let lru = sessions.iter().filter(|((c, _), _)| *c == client).filter_map(|(k, s)| s.try_lock().ok().map(|s| (s.last_used, k.clone()))).min();
                match lru {
                    Some((_, k)) => {
                        sessions.remove(&k);
                        tracing::info!("session \"{}\" evicted (least recently used) for \"{}\": the client's {share} sessions are in use", k.1, key.1);
                    }
                    None => return Err(Status::resource_exhausted(format!("session: all {share} sessions of this client are in a call right now"))),
                }
            }
        }
        sessions.insert(key, Arc::new(tokio::sync::Mutex::new(fresh)));
        Ok(Response::new(ResetResponse {}))
    }

    async fn act(&self, req: Request<ActRequest>) -> Result<Response<ActResponse>, Status> {
        let _guard = InFlight::enter(&self.batcher.in_flight);
        let client = client_of(&req);
        let req = req.into_inner();
        let session = self.session(&client, &req.session)?;
        let obs = req.observation.as_ref().ok_or_else(|| Status::invalid_argument("observation: missing"))?;
        let obs = observation_to_tensors(obs, &self.loaded.spec, "observation")?;
        let mut s = session.lock().await;
        s.observe(obs);
        let spec = &self.loaded.spec;
        let (da, start) = (spec.action_dim as usize, spec.first_action_step);
        // A chunk requested early that has arrived joins the queue (session.rs).
        s.poll_pending(da, start)?;
        let mut out = ActResponse { predicted: false, ..Default::default() };
        loop {
            match s.next_request() {
                Need::Nothing => break,
                Need::Now => {
                    let reply = self.batcher.predict(s.window(), self.seed(req.seed), None).await?;
                    let tail = &reply.action_pred[start.min(spec.horizon) * da..];
                    if let Some(a) = s.push_chunk(&reply.action, tail, &reply.action_pred, da) {
                        out.action = a;
                    }
                    (out.predicted, out.batch_size, out.compute_us) = (true, reply.batch_size as u32, reply.compute_us);
                    break;
                }
                Need::Early(continuation) => {
                    let pending = self.batcher.submit(s.window(), self.seed(req.seed), None, continuation)?;
                    s.set_pending(pending);
                    out.requested = true;
                    break;
                }
                Need::Wait(pending) => {
                    // The robot waits: the chunk takes longer than the delay it was given.
                    let t0 = Instant::now();
                    let reply = Batcher::answer(pending).await?;
                    s.push_early_chunk(&reply.action_pred, da, start)?;
                    out.waited_us = t0.elapsed().as_micros() as u64;
                    (out.predicted, out.batch_size, out.compute_us) = (true, reply.batch_size as u32, reply.compute_us);
                    // With T_e = d the chunk that just arrived is itself due to be continued.
                }
            }
        }
        if out.action.is_empty() {
            out.action = s.pop_action().ok_or_else(|| Status::internal("the policy returned an empty chunk"))?;
        }
        Ok(Response::new(out))
    }

    async fn predict_chunk(&self, req: Request<PredictChunkRequest>) -> Result<Response<PredictChunkResponse>, Status> {
        let _guard = InFlight::enter(&self.batcher.in_flight);
        let req = req.into_inner();
        let inputs = window_to_tensors(&req.window, &self.loaded.spec, "window")?;
        let noise = req.noise.as_ref().map(|t| noise_to_f32(t, &self.loaded.spec, "noise")).transpose()?;
        let reply = self.batcher.predict(inputs, self.seed(req.seed), noise).await?;
        let spec = &self.loaded.spec;
        let da = spec.action_dim;
        Ok(Response::new(PredictChunkResponse {
            actions: Some(f32_tensor(&reply.action, &[reply.action.len() as i64 / da, da])),
            action_pred: Some(f32_tensor(&reply.action_pred, &[reply.action_pred.len() as i64 / da, da])),
            batch_size: reply.batch_size as u32,
            compute_us: reply.compute_us,
        }))
    }
}

/// SHA-256 over the checkpoint: the file, or a directory's files in sorted order (name, then
/// bytes), so that `Info` identifies exactly what is served.
pub fn hash_checkpoint(path: &Path) -> anyhow::Result<String> {
    let mut h = Sha256::new();
    let read = |p: &Path| std::fs::read(p).map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display()));
    if path.is_dir() {
        let mut files: Vec<_> = std::fs::read_dir(path)
            .map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.is_file())
            .collect();
        files.sort();
        for f in files {
            h.update(f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default().as_bytes());
            h.update(read(&f)?);
        }
    } else {
        h.update(read(path)?);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Binds `cfg.listen`, calls `on_bound` with the bound address (port 0 picks one), and serves
/// until `shutdown` resolves; requests in progress are finished first.
///
/// # Errors
/// The checkpoint cannot be loaded, or the address cannot be bound.
pub async fn serve<F>(cfg: ServeConfig, on_bound: impl FnOnce(SocketAddr, &InfoResponse), shutdown: F) -> anyhow::Result<()>
where
    F: Future<Output = ()> + Send,
{
    cfg.validate()?;
    let max_message_bytes = cfg.max_message_bytes;
    let listen = cfg.listen;
    let tls = cfg.tls.clone();
    if cfg.auth_token_file.is_some() && tls.is_none() && !listen.ip().is_loopback() {
        tracing::warn!("--auth-token-file without --tls-cert on {listen}: the tokens cross the network in clear text");
    }
    if cfg.auth_token_file.is_none() && !listen.ip().is_loopback() {
        tracing::warn!("listening on {listen} without --auth-token-file: anyone who reaches this port can drive the robot's policy");
    }
    let t0 = Instant::now();
    let server = tokio::task::spawn_blocking(move || Server::new(cfg)).await??;
    tracing::info!("loaded the policy in {:.1} s", t0.elapsed().as_secs_f64());
    let incoming = tonic::transport::server::TcpIncoming::bind(listen)
        .map_err(|e| anyhow::anyhow!("binding {listen}: {e}"))?
        .with_nodelay(Some(true));
    let bound = incoming.local_addr()?;
    on_bound(bound, &server.info());
    let gate = server.gate();
    let svc = tonic::service::interceptor::InterceptedService::new(PolicyServiceServer::new(server).max_decoding_message_size(max_message_bytes), gate);
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &tls {
        let read = |p: &Path| std::fs::read(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()));
        let identity = tonic::transport::Identity::from_pem(read(&tls.cert)?, read(&tls.key)?);
        builder = builder.tls_config(tonic::transport::ServerTlsConfig::new().identity(identity)).map_err(|e| anyhow::anyhow!("--tls-cert {} / --tls-key {}: {e}", tls.cert.display(), tls.key.display()))?;
    }
    builder.add_service(svc).serve_with_incoming_shutdown(incoming, shutdown).await?;
    Ok(())
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = term => {},
    }
    tracing::info!("shutting down: finishing requests in progress");
}
