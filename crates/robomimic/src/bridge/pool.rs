//! [`Bridge`]: a pool of N simulator workers, each hosting several environments ("slots").
//!
//! Slot `k` lives in worker `k % N` (round robin, so that a partial batch still spreads over
//! the workers); slot numbers go to the workers as they are. Every call sends its request to
//! every worker concerned first and then collects the replies, so the workers step in parallel;
//! each reply has a deadline ([`Timeouts`]).
//!
//! A call over slots returns [`Replies`]: the replies of the workers that answered, in request
//! order, and a [`WorkerError`] for each worker that did not. A worker that exited, wrote a
//! malformed frame or missed its deadline is killed and stays down (later calls on its slots fail
//! at once, naming the first failure); after an `ok: false` reply it keeps serving. The caller
//! decides whether to go on without those episodes ([`Replies::ok`]) or stop
//! ([`Replies::into_result`]).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use serde_json::{Map, Value};

use super::error::{BridgeError, WorkerError, WorkerErrorKind};
use super::frame::Frame;
use super::worker::{Worker, WorkerCommand};
use crate::array::{Array, Dtype};
use crate::hdf5::canonical_obs_key;

/// Deadlines of the calls.
#[derive(Clone, Copy, Debug)]
pub struct Timeouts {
    /// `init` (imports robosuite).
    pub init: Duration,
    /// `reset` (the first one of a slot creates its env: ~5 s of numba JIT in a fresh process).
    pub reset: Duration,
    /// `step`, `render` and `state`.
    pub step: Duration,
    /// `close`, and the wait for the process to exit after it.
    pub close: Duration,
}

impl Timeouts {
    /// The defaults, with the `reset` bound scaled to the slots a worker creates envs for: a
    /// first reset creates every slot's env (its renderer too), ~2–15 s each depending on the
    /// load, so 25 slots on a busy machine took over 300 s (seen on 2 cores beside a training
    /// run). 60 s, plus 30 s per slot, and never below the default.
    pub fn for_slots(slots_per_worker: usize) -> Self {
        let d = Self::default();
        let scaled = Duration::from_secs(60 + 30 * slots_per_worker as u64);
        Self {
            reset: d.reset.max(scaled),
            ..d
        }
    }
}

impl Default for Timeouts {
    fn default() -> Self {
        Self {
            init: Duration::from_secs(120),
            reset: Duration::from_secs(300),
            step: Duration::from_secs(60),
            close: Duration::from_secs(10),
        }
    }
}

/// How to build a [`Bridge`].
#[derive(Clone, Debug)]
pub struct BridgeConfig {
    pub command: WorkerCommand,
    /// Number of worker processes (N).
    pub workers: usize,
    /// Environments per worker; the pool has `workers * slots_per_worker` slots.
    pub slots_per_worker: usize,
    pub timeouts: Timeouts,
}

/// The `init` request.
#[derive(Clone, Debug, PartialEq)]
pub struct InitRequest {
    /// `lift`, `can`, `square` or `transport`.
    pub task: String,
    /// The OSC controller's absolute input (diffusion_policy's `abs_action`).
    pub abs_action: bool,
    /// Observation cameras, e.g. `["agentview", "robot0_eye_in_hand"]`; empty for low-dim.
    pub cameras: Vec<String>,
    pub image_size: usize,
    /// The camera of `render`, if any.
    pub video_camera: Option<String>,
    pub video_size: usize,
    /// Further header fields, for a worker's optional additions to the protocol (the robosuite
    /// worker takes `abs_ref_frame` and `fast_render`); they do not override the fields above.
    pub extra: Map<String, Value>,
}

impl InitRequest {
    /// Low-dim observations, 84-pixel images if cameras are added, agentview videos at 256.
    pub fn new(task: impl Into<String>, abs_action: bool) -> Self {
        Self {
            task: task.into(),
            abs_action,
            cameras: Vec::new(),
            image_size: 84,
            video_camera: Some("agentview".to_owned()),
            video_size: 256,
            extra: Map::new(),
        }
    }

    fn frame(&self) -> Frame {
        Frame::new(self.extra.clone())
            .with("cmd", "init")
            .with("task", self.task.as_str())
            .with("abs_action", self.abs_action)
            .with("cameras", self.cameras.clone())
            .with("image_size", self.image_size)
            .with(
                "video_camera",
                self.video_camera.clone().map_or(Value::Null, Value::from),
            )
            .with("video_size", self.video_size)
    }
}

/// The `init` reply, the same from every worker.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InitInfo {
    /// robosuite's version.
    pub robosuite: String,
    /// MuJoCo's version.
    pub mujoco: String,
    /// 7 (one arm) or 14 (two arms).
    pub action_dim: usize,
    /// The observation keys `reset` and `step` return per slot (robomimic's names), with shapes.
    pub obs_keys: BTreeMap<String, Vec<usize>>,
}

/// One slot's observation, keyed by robomimic's names (`object`, `robot0_eef_pos`,
/// `agentview_image`, ...): f64 low-dim arrays, `u8` `(H, W, 3)` images.
pub type Observation = BTreeMap<String, Array>;

/// A slot's reply to `reset`.
#[derive(Clone, Debug, PartialEq)]
pub struct SlotReset {
    pub slot: usize,
    pub seed: u64,
    pub obs: Observation,
}

/// A slot's reply to `step`.
#[derive(Clone, Debug, PartialEq)]
pub struct SlotStep {
    pub slot: usize,
    pub reward: f64,
    pub done: bool,
    /// `env._check_success()` after this step.
    pub success: bool,
    pub obs: Observation,
}

/// A slot's reply to `render`.
#[derive(Clone, Debug, PartialEq)]
pub struct SlotFrame {
    pub slot: usize,
    /// `u8` `(video_size, video_size, 3)`, upright.
    pub video: Array,
}

/// A slot's reply to `state`.
#[derive(Clone, Debug, PartialEq)]
pub struct SlotState {
    pub slot: usize,
    /// `env.sim.get_state().flatten()`.
    pub states: Vec<f64>,
    pub model_xml: String,
}

/// The outcome of a call over slots.
#[derive(Debug)]
pub struct Replies<T> {
    /// The slots whose worker answered, in the order of the request.
    pub ok: Vec<T>,
    /// One error per worker that did not.
    pub failed: Vec<WorkerError>,
}

impl<T> Replies<T> {
    pub fn is_complete(&self) -> bool {
        self.failed.is_empty()
    }

    /// Every slot's reply, or the workers' errors.
    pub fn into_result(self) -> Result<Vec<T>, BridgeError> {
        if self.failed.is_empty() {
            Ok(self.ok)
        } else {
            Err(BridgeError::Workers(self.failed))
        }
    }
}

/// The pool of simulator workers.
#[derive(Debug)]
pub struct Bridge {
    workers: Vec<Worker>,
    slots_per_worker: usize,
    timeouts: Timeouts,
    /// The seed of each slot's current episode.
    seeds: Vec<Option<u64>>,
    init: Option<InitInfo>,
}

/// A reply header's field, for messages.
fn bad_reply(cmd: &str, reason: impl Into<String>) -> WorkerErrorKind {
    WorkerErrorKind::BadReply {
        cmd: cmd.to_owned(),
        reason: reason.into(),
    }
}

impl Bridge {
    /// Starts `config.workers` workers (none is sent anything yet).
    pub fn spawn(config: BridgeConfig) -> Result<Self, BridgeError> {
        if config.workers == 0 || config.slots_per_worker == 0 {
            return Err(BridgeError::Usage(
                "a bridge needs at least one worker and one slot per worker".into(),
            ));
        }
        let mut workers = Vec::with_capacity(config.workers);
        for index in 0..config.workers {
            // Workers already started are killed when `workers` drops.
            workers.push(
                Worker::spawn(index, &config.command).map_err(|e| BridgeError::Workers(vec![e]))?,
            );
        }
        Ok(Self {
            seeds: vec![None; config.workers * config.slots_per_worker],
            workers,
            slots_per_worker: config.slots_per_worker,
            timeouts: config.timeouts,
            init: None,
        })
    }

    pub fn num_workers(&self) -> usize {
        self.workers.len()
    }

    pub fn num_slots(&self) -> usize {
        self.workers.len() * self.slots_per_worker
    }

    /// The worker hosting `slot`.
    pub fn worker_of(&self, slot: usize) -> usize {
        slot % self.workers.len()
    }

    /// The slots `worker` hosts.
    pub fn slots_of(&self, worker: usize) -> Vec<usize> {
        (0..self.num_slots())
            .filter(|&s| self.worker_of(s) == worker)
            .collect()
    }

    /// The seed of `slot`'s current episode.
    pub fn seed_of(&self, slot: usize) -> Option<u64> {
        self.seeds.get(slot).copied().flatten()
    }

    pub fn worker(&self, index: usize) -> Option<&Worker> {
        self.workers.get(index)
    }

    /// Whether the worker hosting `slot` is still serving.
    pub fn slot_is_up(&self, slot: usize) -> bool {
        slot < self.num_slots()
            && self
                .workers
                .get(self.worker_of(slot))
                .is_some_and(Worker::is_up)
    }

    /// The `init` reply, once `init` succeeded.
    pub fn init_info(&self) -> Option<&InitInfo> {
        self.init.as_ref()
    }

    /// Adds the worker's slots and seeds to an error.
    fn with_context(&self, mut e: WorkerError) -> WorkerError {
        e.slots = self
            .slots_of(e.worker)
            .into_iter()
            .map(|s| (s, self.seed_of(s)))
            .collect();
        e
    }

    fn context_error(&self, worker: usize, kind: WorkerErrorKind) -> WorkerError {
        let stderr_tail = self
            .workers
            .get(worker)
            .map(Worker::stderr_tail)
            .unwrap_or_default();
        self.with_context(WorkerError {
            worker,
            slots: Vec::new(),
            kind,
            stderr_tail,
        })
    }

    /// Sends `frames[w]` to worker `w` for each given worker, then collects the replies, each
    /// checked for `ok`.
    fn round_trip(
        &mut self,
        frames: Vec<(usize, Frame)>,
        timeout: Duration,
    ) -> Vec<(usize, Result<Frame, WorkerError>)> {
        let mut sent = Vec::with_capacity(frames.len());
        for (w, frame) in frames {
            let cmd = super::worker::command_of(&frame);
            let result = match self.workers.get_mut(w) {
                Some(worker) => worker.send(&frame),
                None => continue,
            };
            sent.push((w, cmd, result));
        }
        let deadline = Instant::now() + timeout;
        let mut out = Vec::with_capacity(sent.len());
        for (w, cmd, result) in sent {
            let Some(worker) = self.workers.get_mut(w) else {
                continue;
            };
            let reply = result.and_then(|()| {
                let left = deadline.saturating_duration_since(Instant::now());
                let reply = worker.recv(&cmd, left);
                // A worker that missed the shared deadline had the full timeout since the send.
                reply.map_err(|mut e| {
                    if let WorkerErrorKind::Timeout { after, .. } = &mut e.kind {
                        *after = timeout;
                    }
                    e
                })
            });
            let reply = reply.and_then(|frame| worker.check_ok(&cmd, frame));
            out.push((w, reply.map_err(|e| self.with_context_of(w, e))));
        }
        out
    }

    fn with_context_of(&self, w: usize, mut e: WorkerError) -> WorkerError {
        e.worker = w;
        self.with_context(e)
    }

    /// Sends `init` to every worker; they must all succeed and agree.
    pub fn init(&mut self, request: &InitRequest) -> Result<InitInfo, BridgeError> {
        let frames = (0..self.workers.len())
            .map(|w| (w, request.frame()))
            .collect();
        let mut infos = Vec::new();
        let mut failed = Vec::new();
        for (w, reply) in self.round_trip(frames, self.timeouts.init) {
            match reply
                .and_then(|frame| parse_init(&frame).map_err(|kind| self.context_error(w, kind)))
            {
                Ok(info) => infos.push((w, info)),
                Err(e) => failed.push(e),
            }
        }
        if !failed.is_empty() {
            return Err(BridgeError::Workers(failed));
        }
        let mut infos = infos.into_iter();
        let Some((_, first)) = infos.next() else {
            return Err(BridgeError::Usage("no worker to init".into()));
        };
        for (w, info) in infos {
            if info != first {
                return Err(BridgeError::InitMismatch {
                    worker: w,
                    first: format!("{first:?}"),
                    other: format!("{info:?}"),
                });
            }
        }
        self.init = Some(first.clone());
        Ok(first)
    }

    /// Checks that `slots` are distinct slots of the pool, and groups them by worker, in order.
    fn group(
        &self,
        slots: impl Iterator<Item = usize>,
    ) -> Result<BTreeMap<usize, Vec<usize>>, BridgeError> {
        let mut seen = vec![false; self.num_slots()];
        let mut by_worker: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for slot in slots {
            match seen.get_mut(slot) {
                None => {
                    return Err(BridgeError::Usage(format!(
                        "slot {slot} is not in the pool of {} slots",
                        self.num_slots()
                    )))
                }
                Some(true) => {
                    return Err(BridgeError::Usage(format!("slot {slot} is given twice")))
                }
                Some(s) => *s = true,
            }
            by_worker
                .entry(self.worker_of(slot))
                .or_default()
                .push(slot);
        }
        Ok(by_worker)
    }

    fn require_init(&self) -> Result<&InitInfo, BridgeError> {
        self.init
            .as_ref()
            .ok_or_else(|| BridgeError::Usage("`init` has not succeeded".into()))
    }

    /// Every slot of `slots` has had a `reset`.
    fn require_reset(
        &self,
        slots: impl Iterator<Item = usize>,
        cmd: &str,
    ) -> Result<(), BridgeError> {
        for slot in slots {
            if slot < self.num_slots() && self.seed_of(slot).is_none() {
                return Err(BridgeError::Usage(format!(
                    "{cmd}: slot {slot} has not been reset"
                )));
            }
        }
        Ok(())
    }

    /// Resets each slot's env with its seed (creating the env the first time): the initial
    /// layout depends only on the seed.
    pub fn reset(&mut self, slots: &[(usize, u64)]) -> Result<Replies<SlotReset>, BridgeError> {
        self.require_init()?;
        let by_worker = self.group(slots.iter().map(|&(s, _)| s))?;
        for &(slot, seed) in slots {
            if let Some(s) = self.seeds.get_mut(slot) {
                *s = Some(seed);
            }
        }
        let seed_of: BTreeMap<usize, u64> = slots.iter().copied().collect();
        let frames = by_worker
            .iter()
            .map(|(&w, ws)| {
                let list: Vec<Value> = ws
                    .iter()
                    .map(|s| serde_json::json!({"slot": s, "seed": seed_of.get(s).copied().unwrap_or_default()}))
                    .collect();
                (w, Frame::command("reset").with("slots", list))
            })
            .collect();
        let timeout = self.timeouts.reset;
        self.collect(
            by_worker,
            frames,
            timeout,
            slots.iter().map(|&(s, _)| s),
            |this, frame, slot| {
                Ok(SlotReset {
                    slot,
                    seed: seed_of.get(&slot).copied().unwrap_or_default(),
                    obs: this.observation(frame, slot, "reset")?,
                })
            },
        )
    }

    /// Steps each slot with its action (`action_dim` numbers, as `init` said).
    pub fn step(&mut self, actions: &[(usize, &[f64])]) -> Result<Replies<SlotStep>, BridgeError> {
        let action_dim = self.require_init()?.action_dim;
        if let Some((slot, a)) = actions.iter().find(|(_, a)| a.len() != action_dim) {
            return Err(BridgeError::Usage(format!(
                "slot {slot}: action of {} numbers, the env takes {action_dim}",
                a.len()
            )));
        }
        let by_worker = self.group(actions.iter().map(|&(s, _)| s))?;
        self.require_reset(actions.iter().map(|&(s, _)| s), "step")?;
        let action_of: BTreeMap<usize, &[f64]> = actions.iter().copied().collect();
        let mut frames = Vec::with_capacity(by_worker.len());
        for (&w, ws) in &by_worker {
            let mut data = Vec::with_capacity(ws.len() * action_dim);
            for s in ws {
                data.extend_from_slice(action_of.get(s).copied().unwrap_or_default());
            }
            let action = Array::from_f64(vec![ws.len(), action_dim], data)
                .map_err(|e| BridgeError::Usage(format!("step: {e}")))?;
            frames.push((
                w,
                Frame::command("step")
                    .with("slots", ws.clone())
                    .with_array("action", action),
            ));
        }
        let timeout = self.timeouts.step;
        self.collect(
            by_worker,
            frames,
            timeout,
            actions.iter().map(|&(s, _)| s),
            |this, frame, slot| {
                let info = step_info(frame, slot)?;
                Ok(SlotStep {
                    slot,
                    reward: info.0,
                    done: info.1,
                    success: info.2,
                    obs: this.observation(frame, slot, "step")?,
                })
            },
        )
    }

    /// The video camera's frame of each slot.
    pub fn render(&mut self, slots: &[usize]) -> Result<Replies<SlotFrame>, BridgeError> {
        self.query_slots("render", slots, |frame, slot| {
            let name = format!("{slot}/video");
            let video = frame
                .array(&name)
                .ok_or_else(|| bad_reply("render", format!("no array `{name}`")))?;
            if video.dtype() != Dtype::U8 || video.ndim() != 3 || video.shape().get(2) != Some(&3) {
                return Err(bad_reply(
                    "render",
                    format!(
                        "`{name}` is {} {:?}, expected u8 (H, W, 3)",
                        video.dtype(),
                        video.shape()
                    ),
                ));
            }
            Ok(SlotFrame {
                slot,
                video: video.clone(),
            })
        })
    }

    /// The flattened sim state and model XML of each slot.
    pub fn state(&mut self, slots: &[usize]) -> Result<Replies<SlotState>, BridgeError> {
        self.query_slots("state", slots, |frame, slot| {
            let name = format!("{slot}/states");
            let states = frame
                .array(&name)
                .filter(|a| a.ndim() == 1)
                .and_then(Array::as_f64)
                .ok_or_else(|| bad_reply("state", format!("no f64 (S,) array `{name}`")))?
                .to_vec();
            let model_xml = frame
                .header
                .get("model_xml")
                .and_then(|m| m.get(slot.to_string()))
                .and_then(Value::as_str)
                .ok_or_else(|| bad_reply("state", format!("no `model_xml` for slot {slot}")))?
                .to_owned();
            Ok(SlotState {
                slot,
                states,
                model_xml,
            })
        })
    }

    /// A read-only command (`render`, `state`) on reset slots: `{"cmd", "slots"}` to each worker
    /// holding some, the step timeout, each slot's part parsed by `parse`.
    fn query_slots<T>(
        &mut self,
        cmd: &str,
        slots: &[usize],
        parse: impl Fn(&Frame, usize) -> Result<T, WorkerErrorKind>,
    ) -> Result<Replies<T>, BridgeError> {
        self.require_init()?;
        let by_worker = self.group(slots.iter().copied())?;
        self.require_reset(slots.iter().copied(), cmd)?;
        let frames = by_worker
            .iter()
            .map(|(&w, ws)| (w, Frame::command(cmd).with("slots", ws.clone())))
            .collect();
        let timeout = self.timeouts.step;
        self.collect(
            by_worker,
            frames,
            timeout,
            slots.iter().copied(),
            |_, frame, slot| parse(frame, slot),
        )
    }

    /// Sends the requests, collects the replies, and parses each requested slot's part.
    fn collect<T>(
        &mut self,
        by_worker: BTreeMap<usize, Vec<usize>>,
        frames: Vec<(usize, Frame)>,
        timeout: Duration,
        order: impl Iterator<Item = usize>,
        parse: impl Fn(&Self, &Frame, usize) -> Result<T, WorkerErrorKind>,
    ) -> Result<Replies<T>, BridgeError> {
        let mut per_slot: BTreeMap<usize, T> = BTreeMap::new();
        let mut failed = Vec::new();
        for (w, reply) in self.round_trip(frames, timeout) {
            let parsed = reply.and_then(|frame| {
                let slots = by_worker.get(&w).map(Vec::as_slice).unwrap_or_default();
                slots
                    .iter()
                    .map(|&slot| parse(self, &frame, slot).map(|t| (slot, t)))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|kind| self.context_error(w, kind))
            });
            match parsed {
                Ok(items) => per_slot.extend(items),
                Err(e) => failed.push(e),
            }
        }
        let ok = order.filter_map(|slot| per_slot.remove(&slot)).collect();
        Ok(Replies { ok, failed })
    }

    /// The arrays `"<slot>/<key>"` of a reply, checked against `init`'s `obs_keys` and the
    /// protocol's dtypes (camera images `<camera>_image` u8, the rest f64).
    fn observation(
        &self,
        frame: &Frame,
        slot: usize,
        cmd: &str,
    ) -> Result<Observation, WorkerErrorKind> {
        let prefix = format!("{slot}/");
        let mut obs = Observation::new();
        for (name, array) in &frame.arrays {
            if let Some(key) = name.strip_prefix(&prefix) {
                let want = if key.ends_with("_image") {
                    Dtype::U8
                } else {
                    Dtype::F64
                };
                if array.dtype() != want {
                    return Err(bad_reply(
                        cmd,
                        format!("`{name}` is {}, the protocol says {want}", array.dtype()),
                    ));
                }
                obs.insert(canonical_obs_key(key).to_owned(), array.clone());
            }
        }
        if let Some(init) = &self.init {
            for (key, shape) in &init.obs_keys {
                match obs.get(key) {
                    None => return Err(bad_reply(cmd, format!("no observation `{prefix}{key}`"))),
                    Some(a) if a.shape() != shape.as_slice() => {
                        return Err(bad_reply(
                            cmd,
                            format!(
                                "`{prefix}{key}` has shape {:?}, init said {shape:?}",
                                a.shape()
                            ),
                        ))
                    }
                    Some(_) => {}
                }
            }
        }
        Ok(obs)
    }

    /// Sends `close` to every worker still up and waits for them to exit. Every worker is gone
    /// afterwards, whatever is returned.
    pub fn close(mut self) -> Result<(), BridgeError> {
        let frames = (0..self.workers.len())
            .filter(|&w| self.workers.get(w).is_some_and(Worker::is_up))
            .map(|w| (w, Frame::command("close")))
            .collect();
        let close = self.timeouts.close;
        let mut failed: Vec<WorkerError> = self
            .round_trip(frames, close)
            .into_iter()
            .filter_map(|(_, r)| r.err())
            .collect();
        let mut stuck = Vec::new();
        for worker in &mut self.workers {
            if worker.is_up() && !worker.wait_exit(close) {
                stuck.push(worker.index());
            }
        }
        for w in stuck {
            let kind = WorkerErrorKind::Timeout {
                cmd: "close (exit)".into(),
                after: close,
            };
            failed.push(self.context_error(w, kind));
        }
        if failed.is_empty() {
            Ok(())
        } else {
            Err(BridgeError::Workers(failed))
        }
    }
}

fn parse_init(frame: &Frame) -> Result<InitInfo, WorkerErrorKind> {
    let h = &frame.header;
    let text = |key: &str| -> Result<String, WorkerErrorKind> {
        match h.get(key) {
            Some(Value::String(s)) => Ok(s.clone()),
            Some(other) => Ok(other.to_string()),
            None => Err(bad_reply("init", format!("no `{key}`"))),
        }
    };
    let action_dim = h
        .get("action_dim")
        .and_then(Value::as_u64)
        .and_then(|d| usize::try_from(d).ok())
        .filter(|&d| d > 0)
        .ok_or_else(|| bad_reply("init", "no positive integer `action_dim`"))?;
    let keys: &Map<String, Value> = h
        .get("obs_keys")
        .and_then(Value::as_object)
        .ok_or_else(|| bad_reply("init", "no object `obs_keys`"))?;
    let mut obs_keys = BTreeMap::new();
    for (key, shape) in keys {
        let shape: Option<Vec<usize>> = shape.as_array().and_then(|dims| {
            dims.iter()
                .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
                .collect()
        });
        let shape = shape.ok_or_else(|| {
            bad_reply(
                "init",
                format!("obs_keys `{key}`: shape is not a list of sizes"),
            )
        })?;
        obs_keys.insert(canonical_obs_key(key).to_owned(), shape);
    }
    Ok(InitInfo {
        robosuite: text("robosuite")?,
        mujoco: text("mujoco")?,
        action_dim,
        obs_keys,
    })
}

/// `(reward, done, success)` of `slot` in a step reply's `slots` list.
fn step_info(frame: &Frame, slot: usize) -> Result<(f64, bool, bool), WorkerErrorKind> {
    let list = frame
        .header
        .get("slots")
        .and_then(Value::as_array)
        .ok_or_else(|| bad_reply("step", "no list `slots`"))?;
    let mut found = list
        .iter()
        .filter(|e| e.get("slot").and_then(Value::as_u64) == Some(slot as u64));
    let entry = found
        .next()
        .ok_or_else(|| bad_reply("step", format!("slot {slot} is not in `slots`")))?;
    if found.next().is_some() {
        return Err(bad_reply(
            "step",
            format!("slot {slot} is twice in `slots`"),
        ));
    }
    let reward = entry
        .get("reward")
        .and_then(Value::as_f64)
        .ok_or_else(|| bad_reply("step", format!("slot {slot}: no number `reward`")))?;
    let flag = |key: &str| {
        entry
            .get(key)
            .and_then(Value::as_bool)
            .ok_or_else(|| bad_reply("step", format!("slot {slot}: no boolean `{key}`")))
    };
    Ok((reward, flag("done")?, flag("success")?))
}
