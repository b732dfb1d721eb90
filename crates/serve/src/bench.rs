//! `diffpolicy bench serve`: the server's own cost over loopback, and its behaviour under load.
//!
//! - **Overhead:** one client, sequential requests. Each reply carries the server-side time of
//!   its network call (`compute_us`, measured around the batched call on the model thread), so
//!   `overhead = round trip − compute` is everything else: encoding, HTTP/2 over loopback,
//!   decoding and validation, queueing, the session, and the reply. Measured for
//!   `PredictChunk` (a window of T_o observations, a network call every request) and for `Act`
//!   calls answered from the session's action queue (no network call).
//! - **Load:** N clients, each a closed loop (one request in flight) on its own session, for a
//!   fixed time; throughput, latency percentiles, the batch sizes achieved by the calls that
//!   predicted, errors, and the process's resident memory before and after.
//! - **Soak** (the load with abuse mixed in): a fraction of each client's requests is made bad
//!   on purpose (NaN values, a wrong shape, a missing feature, an unknown session), each
//!   expected to be refused with INVALID_ARGUMENT or NOT_FOUND and counted by status apart from
//!   the good requests, which must all succeed; and `abusers` extra tasks keep opening
//!   connections that vanish mid-call (a 1 ms deadline, then the channel is dropped) and
//!   half-open TCP connections that send half an HTTP/2 preface and then nothing.
//!
//! Observations are synthetic, of the served policy's shapes: vectors from a seeded normal
//! draw, images as random uint8 HWC frames (the raw wire form).
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tonic::transport::Channel;

use crate::config::ServeConfig;
use crate::convert::f32_tensor;
use crate::proto::policy_service_client::PolicyServiceClient;
use crate::proto::{value, ActRequest, Image, InfoRequest, InfoResponse, Observation, PredictChunkRequest, ResetRequest, Value};

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// The server to start (in this process, on a free loopback port).
    pub server: ServeConfig,
    /// Sequential requests for the overhead measurement (after `warmup`).
    pub requests: usize,
    pub warmup: usize,
    /// Concurrent clients of the load test (0: skip it).
    pub clients: usize,
    /// How long the load test runs.
    pub duration: Duration,
    /// The fraction of the load's requests made bad on purpose (0: none).
    pub bad_fraction: f64,
    /// Tasks of vanishing and half-open connections during the load (0: none).
    pub abusers: usize,
}

/// Percentiles of a latency sample, in milliseconds.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub mean: f64,
}

impl Percentiles {
    /// Of `ms` (any order; empty gives NaN).
    pub fn of(ms: &[f64]) -> Self {
        let mut v = ms.to_vec();
        v.sort_by(f64::total_cmp);
        let at = |q: f64| if v.is_empty() { f64::NAN } else { v[((v.len() - 1) as f64 * q).round() as usize] };
        Self { p50: at(0.5), p99: at(0.99), mean: if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 } }
    }
}

/// One overhead row.
#[derive(Debug, Clone, Serialize)]
pub struct OverheadRow {
    /// `PredictChunk` or `Act (queued)`.
    pub call: String,
    /// The encoded request size.
    pub request_bytes: usize,
    pub requests: usize,
    pub round_trip_ms: Percentiles,
    pub compute_ms: Percentiles,
    pub overhead_ms: Percentiles,
}

/// The load test's result.
#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub clients: usize,
    pub seconds: f64,
    pub requests: usize,
    pub errors: usize,
    /// The first error of a good request, if any.
    pub first_error: Option<String>,
    /// Good requests that failed, by status code (empty when the server held).
    pub errors_by_code: BTreeMap<String, usize>,
    /// Bad requests sent on purpose, by what they were.
    pub bad_sent: BTreeMap<String, usize>,
    /// Their answers, by status code (OK would be a bad request accepted).
    pub bad_by_code: BTreeMap<String, usize>,
    /// Calls abandoned mid-way (1 ms deadline, channel dropped) and half-open connections held.
    pub vanished_calls: usize,
    pub half_open_connections: usize,
    /// Whether the server still answered `Info` after the load.
    pub alive_after: bool,
    pub requests_per_s: f64,
    pub latency_ms: Percentiles,
    /// Latency of the calls that predicted a chunk.
    pub predicted_latency_ms: Percentiles,
    /// Batch size → how many predicting calls were served in a batch of that size.
    pub batch_sizes: BTreeMap<u32, usize>,
    pub mean_batch: f64,
    /// Resident memory of this process (server and clients): before the load, after its first
    /// tenth (allocator and libtorch buffers warmed up at full batch), and at the end.
    pub rss_start_mib: f64,
    pub rss_warm_mib: f64,
    pub rss_end_mib: f64,
    /// (seconds into the load, MiB) every tenth of the duration.
    pub rss_timeline_mib: Vec<(f64, f64)>,
}

/// Everything `bench serve` measured.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub policy: String,
    pub format: String,
    pub features: Vec<String>,
    pub num_inference_steps: u32,
    pub overhead: Vec<OverheadRow>,
    pub load: Option<LoadReport>,
}

/// Starts the server and runs both measurements.
///
/// # Errors
/// The server does not start, or a request of the overhead measurement fails.
pub async fn run(opts: &BenchOptions) -> anyhow::Result<BenchReport> {
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (bound_tx, bound_rx) = tokio::sync::oneshot::channel();
    let cfg = ServeConfig { listen: SocketAddr::from(([127, 0, 0, 1], 0)), ..opts.server.clone() };
    let server = tokio::spawn(crate::service::serve(
        cfg,
        move |addr, _| {
            let _ = bound_tx.send(addr);
        },
        async move {
            let _ = stopped.await;
        },
    ));
    let addr = match bound_rx.await {
        Ok(a) => a,
        Err(_) => return Err(server.await?.err().unwrap_or_else(|| anyhow::anyhow!("the server stopped before binding"))),
    };
    let url = format!("http://{addr}");
    let mut client = connect(&url).await?;
    let info = client.info(InfoRequest {}).await?.into_inner();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let obs = synthetic_observation(&info, &mut rng);

    let mut overhead = Vec::new();
    overhead.push(overhead_chunk(&mut client, &info, &obs, opts).await?);
    overhead.push(overhead_act(&mut client, &info, &obs, opts).await?);
    let load = if opts.clients > 0 {
        let mut l = load(&url, &obs, opts).await?;
        l.alive_after = client.info(InfoRequest {}).await.is_ok();
        Some(l)
    } else {
        None
    };

    let _ = stop.send(());
    server.await??;
    Ok(BenchReport {
        policy: info.policy.clone(),
        format: info.format.clone(),
        features: info.features.iter().map(|f| format!("{} {:?}", f.key, f.shape)).collect(),
        num_inference_steps: info.num_inference_steps,
        overhead,
        load,
    })
}

async fn connect(url: &str) -> anyhow::Result<PolicyServiceClient<Channel>> {
    Ok(PolicyServiceClient::connect(url.to_string()).await?.max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20))
}

/// One observation of the policy's features: normal vectors, random uint8 HWC images.
pub fn synthetic_observation(info: &InfoResponse, rng: &mut ChaCha8Rng) -> Observation {
    let mut features = BTreeMap::new();
    for f in &info.features {
        let v = if f.dtype == "image" {
            let (c, h, w) = (f.shape[0] as u32, f.shape[1] as u32, f.shape[2] as u32);
            let data: Vec<u8> = (0..c * h * w).map(|_| rng.gen()).collect();
            Value { kind: Some(value::Kind::Image(Image { height: h, width: w, channels: c, data, jpeg: vec![] })) }
        } else {
            let n: i64 = f.shape.iter().product();
            let data: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
            Value { kind: Some(value::Kind::Tensor(f32_tensor(&data, &f.shape))) }
        };
        features.insert(f.key.clone(), v);
    }
    Observation { features }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

async fn overhead_chunk(
    client: &mut PolicyServiceClient<Channel>,
    info: &InfoResponse,
    obs: &Observation,
    opts: &BenchOptions,
) -> anyhow::Result<OverheadRow> {
    let req = PredictChunkRequest { window: vec![obs.clone(); info.n_obs_steps as usize], seed: Some(0), noise: None };
    let bytes = prost::Message::encoded_len(&req);
    let (mut rtt, mut compute) = (Vec::new(), Vec::new());
    for i in 0..opts.warmup + opts.requests {
        let t0 = Instant::now();
        let r = client.predict_chunk(req.clone()).await?.into_inner();
        let dt = ms(t0.elapsed());
        if i >= opts.warmup {
            rtt.push(dt);
            compute.push(r.compute_us as f64 / 1e3);
        }
    }
    Ok(row("PredictChunk", bytes, &rtt, &compute))
}

/// `Act` calls answered from the queue: the session predicts once every n_action_steps calls;
/// only the others are timed.
async fn overhead_act(
    client: &mut PolicyServiceClient<Channel>,
    _info: &InfoResponse,
    obs: &Observation,
    opts: &BenchOptions,
) -> anyhow::Result<OverheadRow> {
    client.reset(ResetRequest { session: "bench-overhead".into(), ..Default::default() }).await?;
    let req = ActRequest { session: "bench-overhead".into(), observation: Some(obs.clone()), seed: Some(0) };
    let bytes = prost::Message::encoded_len(&req);
    let (mut rtt, mut compute) = (Vec::new(), Vec::new());
    let mut calls = 0;
    while rtt.len() < opts.requests {
        let t0 = Instant::now();
        let r = client.act(req.clone()).await?.into_inner();
        let dt = ms(t0.elapsed());
        calls += 1;
        if calls > opts.warmup && !r.predicted {
            rtt.push(dt);
            compute.push(0.0);
        }
    }
    Ok(row("Act (from the queue)", bytes, &rtt, &compute))
}

fn row(call: &str, request_bytes: usize, rtt: &[f64], compute: &[f64]) -> OverheadRow {
    let over: Vec<f64> = rtt.iter().zip(compute).map(|(r, c)| r - c).collect();
    OverheadRow {
        call: call.into(),
        request_bytes,
        requests: rtt.len(),
        round_trip_ms: Percentiles::of(rtt),
        compute_ms: Percentiles::of(compute),
        overhead_ms: Percentiles::of(&over),
    }
}

/// What one load client saw.
#[derive(Default)]
struct ClientLog {
    latency: Vec<f64>,
    predicted: Vec<f64>,
    batches: Vec<u32>,
    errors: usize,
    first_error: Option<String>,
    errors_by_code: BTreeMap<String, usize>,
    bad_sent: BTreeMap<String, usize>,
    bad_by_code: BTreeMap<String, usize>,
}

fn count(m: &mut BTreeMap<String, usize>, k: &str) {
    *m.entry(k.to_string()).or_insert(0) += 1;
}

fn merge(into: &mut BTreeMap<String, usize>, from: BTreeMap<String, usize>) {
    for (k, n) in from {
        *into.entry(k).or_insert(0) += n;
    }
}

/// The `k`-th kind of bad request (in turn): a copy of `good` broken one way, and its name.
fn bad_request(good: &ActRequest, k: usize) -> (&'static str, ActRequest) {
    fn first_vector(r: &mut ActRequest) -> Option<&mut crate::proto::Tensor> {
        r.observation.as_mut()?.features.values_mut().find_map(|v| match &mut v.kind {
            Some(value::Kind::Tensor(t)) => Some(t),
            _ => None,
        })
    }
    let mut r = good.clone();
    let what = match k % 4 {
        0 => {
            if let Some(t) = first_vector(&mut r).filter(|t| t.data.len() >= 4) {
                t.data[..4].copy_from_slice(&f32::NAN.to_le_bytes());
            }
            "NaN value"
        }
        1 => {
            if let Some(t) = first_vector(&mut r) {
                t.shape.push(2);
            }
            "wrong shape"
        }
        2 => {
            if let Some(o) = r.observation.as_mut() {
                if let Some(key) = o.features.keys().next().cloned() {
                    o.features.remove(&key);
                }
            }
            "missing feature"
        }
        _ => {
            r.session = "no-such-session".into();
            "unknown session"
        }
    };
    (what, r)
}

/// Connections that vanish mid-call and half-open ones, until `deadline`: (vanished, half-open).
async fn abuse(url: String, addr: SocketAddr, obs: Observation, deadline: Instant) -> (usize, usize) {
    use tokio::io::AsyncWriteExt;
    let (mut vanished, mut opened, mut held) = (0, 0, Vec::new());
    while Instant::now() < deadline {
        if let Ok(mut c) = connect(&url).await {
            let req = ActRequest { session: "abuser".into(), observation: Some(obs.clone()), seed: None };
            let _ = c.reset(ResetRequest { session: "abuser".into(), ..Default::default() }).await;
            // Gone before the answer: the call is cancelled and the channel dropped.
            let _ = tokio::time::timeout(Duration::from_millis(1), c.act(req)).await;
            vanished += 1;
        }
        // Half an HTTP/2 preface, then silence; at most 64 held open at a time.
        if let Ok(mut s) = tokio::net::TcpStream::connect(addr).await {
            let _ = s.write_all(b"PRI * HTTP/2.0\r\n").await;
            opened += 1;
            held.push(s);
            if held.len() > 64 {
                held.remove(0);
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    (vanished, opened)
}

async fn load(url: &str, obs: &Observation, opts: &BenchOptions) -> anyhow::Result<LoadReport> {
    // Warm up every session (and the allocator) before the first memory reading.
    let mut clients = Vec::new();
    for i in 0..opts.clients {
        let mut c = connect(url).await?;
        let session = format!("bench-load-{i}");
        c.reset(ResetRequest { session: session.clone(), ..Default::default() }).await?;
        c.act(ActRequest { session: session.clone(), observation: Some(obs.clone()), seed: None }).await?;
        clients.push((c, session));
    }
    let rss_start_mib = rss_mib();
    let t0 = Instant::now();
    let deadline = t0 + opts.duration;
    let mut tasks = Vec::new();
    let abusers: Vec<_> = (0..opts.abusers).map(|_| tokio::spawn(abuse(url.to_string(), addr_of(url), obs.clone(), deadline))).collect();
    for (i, (mut c, session)) in clients.into_iter().enumerate() {
        let obs = obs.clone();
        let bad_fraction = opts.bad_fraction;
        tasks.push(tokio::spawn(async move {
            let mut log = ClientLog::default();
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + i as u64);
            let mut bad_kind = i;
            while Instant::now() < deadline {
                let req = ActRequest { session: session.clone(), observation: Some(obs.clone()), seed: None };
                if bad_fraction > 0.0 && rng.gen_bool(bad_fraction.min(1.0)) {
                    let (what, bad) = bad_request(&req, bad_kind);
                    bad_kind += 1;
                    count(&mut log.bad_sent, what);
                    let code = match c.act(bad).await {
                        Ok(_) => "OK".to_string(),
                        Err(e) => format!("{:?}", e.code()),
                    };
                    count(&mut log.bad_by_code, &code);
                    continue;
                }
                let t = Instant::now();
                match c.act(req).await {
                    Ok(r) => {
                        let r = r.into_inner();
                        let dt = ms(t.elapsed());
                        log.latency.push(dt);
                        if r.predicted {
                            log.predicted.push(dt);
                            log.batches.push(r.batch_size);
                        }
                    }
                    Err(e) => {
                        log.errors += 1;
                        count(&mut log.errors_by_code, &format!("{:?}", e.code()));
                        log.first_error.get_or_insert_with(|| format!("{}: {}", e.code(), e.message()));
                    }
                }
            }
            log
        }));
    }
    let tenth = opts.duration / 10;
    let rss_timeline = tokio::spawn(async move {
        let mut out = Vec::new();
        for k in 1..=9 {
            tokio::time::sleep_until((t0 + tenth * k).into()).await;
            out.push((t0.elapsed().as_secs_f64(), rss_mib()));
        }
        out
    });
    let mut all = ClientLog::default();
    for t in tasks {
        let log = t.await?;
        all.latency.extend(log.latency);
        all.predicted.extend(log.predicted);
        all.batches.extend(log.batches);
        all.errors += log.errors;
        if all.first_error.is_none() {
            all.first_error = log.first_error;
        }
        merge(&mut all.errors_by_code, log.errors_by_code);
        merge(&mut all.bad_sent, log.bad_sent);
        merge(&mut all.bad_by_code, log.bad_by_code);
    }
    let (mut vanished_calls, mut half_open_connections) = (0, 0);
    for a in abusers {
        let (v, h) = a.await?;
        vanished_calls += v;
        half_open_connections += h;
    }
    let seconds = t0.elapsed().as_secs_f64();
    let rss_timeline = rss_timeline.await?;
    let mut batch_sizes = BTreeMap::new();
    for b in &all.batches {
        *batch_sizes.entry(*b).or_insert(0) += 1;
    }
    let mean_batch = all.batches.iter().map(|&b| f64::from(b)).sum::<f64>() / all.batches.len().max(1) as f64;
    Ok(LoadReport {
        clients: opts.clients,
        seconds,
        requests: all.latency.len(),
        errors: all.errors,
        first_error: all.first_error,
        errors_by_code: all.errors_by_code,
        bad_sent: all.bad_sent,
        bad_by_code: all.bad_by_code,
        vanished_calls,
        half_open_connections,
        alive_after: false,
        requests_per_s: all.latency.len() as f64 / seconds,
        latency_ms: Percentiles::of(&all.latency),
        predicted_latency_ms: Percentiles::of(&all.predicted),
        batch_sizes,
        mean_batch,
        rss_start_mib,
        rss_warm_mib: rss_timeline.first().map_or(f64::NAN, |&(_, m)| m),
        rss_end_mib: rss_mib(),
        rss_timeline_mib: rss_timeline,
    })
}

/// The socket address of an `http://host:port` URL (the server's, bound by this process).
fn addr_of(url: &str) -> SocketAddr {
    url.trim_start_matches("http://").parse().unwrap_or_else(|_| SocketAddr::from(([127, 0, 0, 1], 0)))
}

/// This process's resident memory (Linux; NaN elsewhere).
fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// The report as Markdown tables.
pub fn table(r: &BenchReport) -> String {
    let mut s = format!("{} ({}), {} steps per chunk; features: {}\n\n", r.policy, r.format, r.num_inference_steps, r.features.join(", "));
    s += "| call | request | n | round trip p50 / p99 | compute p50 / p99 | overhead p50 / p99 |\n|---|---:|---:|---:|---:|---:|\n";
    for o in &r.overhead {
        s += &format!(
            "| {} | {:.1} KiB | {} | {:.3} / {:.3} ms | {:.3} / {:.3} ms | **{:.3}** / {:.3} ms |\n",
            o.call,
            o.request_bytes as f64 / 1024.0,
            o.requests,
            o.round_trip_ms.p50,
            o.round_trip_ms.p99,
            o.compute_ms.p50,
            o.compute_ms.p99,
            o.overhead_ms.p50,
            o.overhead_ms.p99
        );
    }
    if let Some(l) = &r.load {
        s += &format!(
            "\nload: {} clients for {:.0} s: {} requests ({:.0}/s), {} errors; latency p50 {:.2} ms, p99 {:.2} ms; \
             predicting calls p50 {:.2} ms, p99 {:.2} ms; mean batch {:.2} ({}); RSS {:.0} MiB before, {:.0} MiB after the first tenth, {:.0} MiB at the end\n",
            l.clients,
            l.seconds,
            l.requests,
            l.requests_per_s,
            l.errors,
            l.latency_ms.p50,
            l.latency_ms.p99,
            l.predicted_latency_ms.p50,
            l.predicted_latency_ms.p99,
            l.mean_batch,
            l.batch_sizes.iter().map(|(b, n)| format!("{b}×{n}")).collect::<Vec<_>>().join(", "),
            l.rss_start_mib,
            l.rss_warm_mib,
            l.rss_end_mib
        );
        s += &format!(
            "RSS over the load: {}\n",
            l.rss_timeline_mib.iter().map(|(t, m)| format!("{t:.0} s {m:.0}")).collect::<Vec<_>>().join(", ")
        );
        if let Some(e) = &l.first_error {
            s += &format!("first error: {e}\n");
        }
        let list = |m: &BTreeMap<String, usize>| if m.is_empty() { "none".to_string() } else { m.iter().map(|(k, n)| format!("{k} {n}")).collect::<Vec<_>>().join(", ") };
        if !l.bad_sent.is_empty() || l.vanished_calls > 0 {
            s += &format!(
                "good requests failed: {}; bad requests sent: {}; their answers: {}; calls vanished mid-way: {}; half-open connections: {}; server alive after: {}\n",
                list(&l.errors_by_code),
                list(&l.bad_sent),
                list(&l.bad_by_code),
                l.vanished_calls,
                l.half_open_connections,
                l.alive_after
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_pick_ranks() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let p = Percentiles::of(&v);
        assert_eq!((p.p50, p.p99), (51.0, 99.0));
        assert!((p.mean - 50.5).abs() < 1e-12);
        assert!(Percentiles::of(&[]).p50.is_nan());
    }
}
