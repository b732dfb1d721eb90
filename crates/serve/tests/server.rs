//! `diffpolicy serve` in process, against the LeRobot fixture checkpoint (state + one 96x96
//! camera, DDIM 10 steps): the reference's actions over the wire, the receding horizon, seeded
//! batch-invariant noise, temporal ensembling, and every bad request the issue lists, each
//! answered with a status naming the field while the server keeps serving.
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::Duration;

use diffpolicy_nn::fixtures::{check_close_f32, tol};
use diffpolicy_nn::nn::read_safetensors;
use diffpolicy_serve::proto::policy_service_client::PolicyServiceClient;
use diffpolicy_serve::proto::{
    value, ActRequest, DType, Image, InfoRequest, Observation, PredictChunkRequest, ResetRequest, Tensor as WireTensor, Value,
};
use diffpolicy_serve::ServeConfig;
use tch::Tensor;
use tonic::transport::Channel;
use tonic::Code;

struct Running {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    done: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

impl Running {
    async fn client(&self) -> PolicyServiceClient<Channel> {
        PolicyServiceClient::connect(format!("http://{}", self.addr)).await.unwrap().max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20)
    }

    async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(Duration::from_secs(30), self.done.take().unwrap()).await.expect("shutdown within 30 s").unwrap().unwrap();
    }
}

fn checkpoint() -> std::path::PathBuf {
    diffpolicy_nn::fixtures::fixture("lerobot_diffusion_small/pretrained_model").expect("fixture lerobot_diffusion_small")
}

async fn start(cfg: ServeConfig) -> Running {
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (bound_tx, bound_rx) = tokio::sync::oneshot::channel();
    let cfg = ServeConfig { checkpoint: checkpoint(), listen: "127.0.0.1:0".parse().unwrap(), threads: Some(1), ..cfg };
    let done = tokio::spawn(diffpolicy_serve::serve(
        cfg,
        move |addr, _| {
            let _ = bound_tx.send(addr);
        },
        async move {
            let _ = stopped.await;
        },
    ));
    let addr = bound_rx.await.expect("the server bound an address");
    Running { addr, stop: Some(stop), done: Some(done) }
}

fn io() -> BTreeMap<String, Tensor> {
    read_safetensors(&diffpolicy_nn::fixtures::fixture("lerobot_diffusion_small/io.safetensors").unwrap()).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    let t = t.to_kind(tch::Kind::Float).contiguous();
    let mut v = vec![0f32; t.numel()];
    t.copy_data(&mut v, t.numel());
    v
}

fn f32_tensor(v: &[f32], shape: &[i64]) -> WireTensor {
    WireTensor { shape: shape.to_vec(), dtype: DType::DtypeFloat32 as i32, data: v.iter().flat_map(|x| x.to_le_bytes()).collect() }
}

fn tensor_value(t: WireTensor) -> Value {
    Value { kind: Some(value::Kind::Tensor(t)) }
}

/// Item `b`, step `s` of the fixture's raw windows, as an observation.
fn observation(io: &BTreeMap<String, Tensor>, b: i64, s: i64) -> Observation {
    let state = io["raw.observation.state"].get(b).get(s);
    let image = io["raw.observation.image"].get(b).get(s);
    let mut features = BTreeMap::new();
    features.insert("observation.state".to_string(), tensor_value(f32_tensor(&values(&state), &[2])));
    features.insert("observation.image".to_string(), tensor_value(f32_tensor(&values(&image), &[3, 96, 96])));
    Observation { features }
}

fn from_wire(t: &WireTensor) -> Vec<f32> {
    t.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_the_reference_actions_and_the_receding_horizon() {
    let server = start(ServeConfig::default()).await;
    let mut c = server.client().await;
    let io = io();

    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    let keys: Vec<&str> = info.features.iter().map(|f| f.key.as_str()).collect();
    assert_eq!(keys, ["observation.state", "observation.image"]);
    assert_eq!((info.n_obs_steps, info.horizon, info.n_action_steps, info.num_inference_steps), (2, 16, 8, 10));
    assert_eq!(info.action_shape, [2]);
    assert_eq!(info.model_hash.len(), 64);

    // Every fixture item over the wire, with its initial noise: the reference's chunk.
    let expected = &io["expected.actions"];
    for b in 0..expected.size()[0] {
        let req = PredictChunkRequest {
            window: vec![observation(&io, b, 0), observation(&io, b, 1)],
            seed: None,
            noise: Some(f32_tensor(&values(&io["noise"].get(b)), &[16, 2])),
        };
        let r = c.predict_chunk(req).await.unwrap().into_inner();
        let got = from_wire(r.actions.as_ref().unwrap());
        let want = values(&expected.get(b));
        check_close_f32(&format!("item {b} over the wire vs expected.actions"), &got, &want, tol::SAMPLER).unwrap();
        assert_eq!(r.actions.unwrap().shape, [8, 2]);
        assert_eq!(r.action_pred.unwrap().shape, [16, 2]);
    }

    // Act: a chunk at the first step and every 8 steps after; seeded, the first chunk is the
    // chunk of the window made of two copies of the first observation.
    c.reset(ResetRequest { session: "robot-1".into(), ..Default::default() }).await.unwrap();
    let mut acted = Vec::new();
    let mut predicted = Vec::new();
    for _ in 0..9 {
        let r = c.act(ActRequest { session: "robot-1".into(), observation: Some(observation(&io, 0, 1)), seed: Some(5) }).await.unwrap().into_inner();
        assert_eq!(r.action.len(), 2);
        predicted.push(r.predicted);
        acted.extend(r.action);
    }
    assert_eq!(predicted, [true, false, false, false, false, false, false, false, true]);
    let req = PredictChunkRequest { window: vec![observation(&io, 0, 1), observation(&io, 0, 1)], seed: Some(5), noise: None };
    let chunk = from_wire(&c.predict_chunk(req).await.unwrap().into_inner().actions.unwrap());
    check_close_f32("the session's first chunk vs the window's chunk", &acted[..16], &chunk, tol::SAME_MATH).unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn seeded_samples_do_not_depend_on_the_batch() {
    let server = start(ServeConfig { max_batch: 8, batch_wait: Duration::from_millis(20), ..Default::default() }).await;
    let io = io();
    let req = |seed| PredictChunkRequest { window: vec![observation(&io, 0, 0), observation(&io, 0, 1)], seed: Some(seed), noise: None };
    let mut c = server.client().await;
    let alone: Vec<Vec<f32>> = {
        let mut out = Vec::new();
        for seed in 0..6 {
            out.push(from_wire(&c.predict_chunk(req(seed)).await.unwrap().into_inner().actions.unwrap()));
        }
        out
    };
    let mut tasks = Vec::new();
    for seed in 0..6u64 {
        let mut c = server.client().await;
        let r = req(seed);
        tasks.push(tokio::spawn(async move { c.predict_chunk(r).await.unwrap().into_inner() }));
    }
    let mut max_batch = 0;
    for (seed, t) in tasks.into_iter().enumerate() {
        let r = t.await.unwrap();
        max_batch = max_batch.max(r.batch_size);
        let got = from_wire(r.actions.as_ref().unwrap());
        // Another batch size runs other kernels: equal to float32 rounding, not bit for bit.
        check_close_f32(&format!("seed {seed} in a batch of {} vs alone", r.batch_size), &got, &alone[seed], tol::SAME_MATH).unwrap();
    }
    assert!(max_batch > 1, "concurrent requests were batched");
    assert!(max_abs_diff(&alone[0], &alone[1]) > 1e-2, "different seeds, different samples");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn temporal_ensembling_predicts_every_step_and_averages() {
    let server = start(ServeConfig { temporal_ensemble: Some(0.01), ..Default::default() }).await;
    let mut c = server.client().await;
    let io = io();
    c.reset(ResetRequest { session: "s".into(), ..Default::default() }).await.unwrap();
    let act = |c: &mut PolicyServiceClient<Channel>, seed| {
        let req = ActRequest { session: "s".into(), observation: Some(observation(&io, 0, 1)), seed: Some(seed) };
        let mut c = c.clone();
        async move { c.act(req).await.unwrap().into_inner() }
    };
    let first = act(&mut c, 1).await;
    let second = act(&mut c, 2).await;
    assert!(first.predicted && second.predicted, "a chunk at every step");
    // The first action is the first chunk's own; the second averages two predictions.
    let window = vec![observation(&io, 0, 1), observation(&io, 0, 1)];
    let pred = |seed| PredictChunkRequest { window: window.clone(), seed: Some(seed), noise: None };
    let p1 = from_wire(&c.predict_chunk(pred(1)).await.unwrap().into_inner().action_pred.unwrap());
    let p2 = from_wire(&c.predict_chunk(pred(2)).await.unwrap().into_inner().action_pred.unwrap());
    // first_action_step = 1: chunk 1's step-1 prediction is p1[2..4], chunk 2's is p2[2..4]
    // (its window is two copies of the same observation, as chunk 1's).
    check_close_f32("first ensembled action vs chunk 1's", &first.action, &p1[2..4], tol::SAME_MATH).unwrap();
    let w = (-0.01f32).exp();
    let want: Vec<f32> = (0..2).map(|d| (p1[4 + d] + w * p2[2 + d]) / (1.0 + w)).collect();
    check_close_f32("second ensembled action vs the weighted mean", &second.action, &want, tol::SAME_MATH).unwrap();
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_a_status_naming_the_field() {
    let server = start(ServeConfig { max_message_bytes: 512 << 10, ..Default::default() }).await;
    let mut c = server.client().await;
    let io = io();
    c.reset(ResetRequest { session: "r".into(), ..Default::default() }).await.unwrap();
    let good = observation(&io, 0, 1);
    let with = |key: &str, v: Option<Value>| {
        let mut o = good.clone();
        match v {
            Some(v) => o.features.insert(key.to_string(), v),
            None => o.features.remove(key),
        };
        o
    };
    let state = |data: Vec<f32>, shape: &[i64]| Some(tensor_value(f32_tensor(&data, shape)));
    let cases: Vec<(&str, Observation, &str)> = vec![
        ("missing key", with("observation.state", None), "observation.features[\"observation.state\"]: missing"),
        ("unknown key", with("observation.velocity", state(vec![0.0; 2], &[2])), "observation.features[\"observation.velocity\"]: unknown feature"),
        ("wrong shape", with("observation.state", state(vec![0.0; 3], &[3])), "expected shape [2], got [3]"),
        (
            "wrong dtype",
            with("observation.state", Some(tensor_value(WireTensor { shape: vec![2], dtype: DType::DtypeUint8 as i32, data: vec![1, 2] }))),
            "uint8 is for images",
        ),
        ("unknown dtype", with("observation.state", Some(tensor_value(WireTensor { shape: vec![2], dtype: 9, data: vec![0; 8] }))), "unknown dtype 9"),
        ("short data", with("observation.state", Some(tensor_value(WireTensor { shape: vec![2], dtype: 0, data: vec![0; 7] }))), "7 bytes of data"),
        ("NaN", with("observation.state", state(vec![1.0, f32::NAN], &[2])), "element 1 is NaN"),
        ("Inf", with("observation.state", state(vec![f32::INFINITY, 1.0], &[2])), "element 0 is inf"),
        (
            "image size",
            with("observation.image", Some(Value { kind: Some(value::Kind::Image(Image { height: 64, width: 64, channels: 3, data: vec![0; 64 * 64 * 3], jpeg: vec![] })) })),
            "expected a 96x96x3 (HWC) image, got 64x64x3",
        ),
        (
            "bad jpeg",
            with("observation.image", Some(Value { kind: Some(value::Kind::Image(Image { height: 0, width: 0, channels: 3, data: vec![], jpeg: vec![1, 2, 3] })) })),
            "observation.features[\"observation.image\"]: jpeg",
        ),
        ("float image out of range", with("observation.image", state(vec![2.0; 3 * 96 * 96], &[3, 96, 96])), "must lie in [0, 1]"),
        ("no value", with("observation.state", Some(Value { kind: None })), "no value"),
    ];
    for (what, obs, needle) in cases {
        let e = c.act(ActRequest { session: "r".into(), observation: Some(obs), seed: None }).await.expect_err(what);
        assert_eq!(e.code(), Code::InvalidArgument, "{what}: {e:?}");
        assert!(e.message().contains(needle), "{what}: {:?} should contain {needle:?}", e.message());
    }
    let e = c.act(ActRequest { session: "r".into(), observation: None, seed: None }).await.unwrap_err();
    assert_eq!((e.code(), e.message()), (Code::InvalidArgument, "observation: missing"));

    let e = c.act(ActRequest { session: "nobody".into(), observation: Some(good.clone()), seed: None }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains("unknown session \"nobody\""), "{}", e.message());

    let e = c.predict_chunk(PredictChunkRequest { window: vec![good.clone()], seed: None, noise: None }).await.unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("expected n_obs_steps = 2"), "{e:?}");
    let e = c
        .predict_chunk(PredictChunkRequest { window: vec![good.clone(), good.clone()], seed: None, noise: Some(f32_tensor(&[0.0; 4], &[2, 2])) })
        .await
        .unwrap_err();
    assert!(e.code() == Code::InvalidArgument && e.message().contains("noise: expected shape [16, 2]"), "{e:?}");

    // Over the 512 KiB limit: one float32 camera frame is 108 KiB, so send a big unknown key.
    let huge = with("observation.extra", state(vec![0.0; 200_000], &[200_000]));
    let e = c.act(ActRequest { session: "r".into(), observation: Some(huge), seed: None }).await.unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
    assert!(e.message().contains("too large"), "{}", e.message());

    // And the server still serves.
    let r = c.act(ActRequest { session: "r".into(), observation: Some(good), seed: None }).await.unwrap().into_inner();
    assert_eq!(r.action.len(), 2);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_is_an_explicit_error_and_sessions_are_bounded() {
    let server = start(ServeConfig { max_queue: 1, max_batch: 1, max_sessions: 2, batch_wait: Duration::ZERO, ..Default::default() }).await;
    let io = io();
    let mut tasks = Vec::new();
    for seed in 0..12u64 {
        let mut c = server.client().await;
        let req = PredictChunkRequest { window: vec![observation(&io, 0, 0), observation(&io, 0, 1)], seed: Some(seed), noise: None };
        tasks.push(tokio::spawn(async move { c.predict_chunk(req).await }));
    }
    let (mut ok, mut busy) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            Ok(_) => ok += 1,
            Err(e) if e.code() == Code::ResourceExhausted => {
                assert!(e.message().contains("--max-queue"), "{}", e.message());
                busy += 1;
            }
            Err(e) => panic!("unexpected {e:?}"),
        }
    }
    assert!(ok >= 1 && busy >= 1, "ok {ok}, refused {busy}");

    let mut c = server.client().await;
    for s in ["a", "b"] {
        c.reset(ResetRequest { session: s.into(), ..Default::default() }).await.unwrap();
    }
    // At --max-sessions a new session pushes out the least recently used one ("a"), so a flood
    // of made-up sessions cannot lock new clients out; the evicted one must reset again.
    c.reset(ResetRequest { session: "c".into(), ..Default::default() }).await.unwrap();
    let good = observation(&io, 0, 0);
    let e = c.act(ActRequest { session: "a".into(), observation: Some(good.clone()), seed: None }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{}", e.message());
    c.act(ActRequest { session: "b".into(), observation: Some(good), seed: None }).await.unwrap();
    // Names are bounded.
    let e = c.reset(ResetRequest { session: "x".repeat(257), ..Default::default() }).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("at most 256"), "{}", e.message());
    // Resetting an open session is always allowed, and the server still predicts.
    c.reset(ResetRequest { session: "a".into(), ..Default::default() }).await.unwrap();
    let req = PredictChunkRequest { window: vec![observation(&io, 0, 0), observation(&io, 0, 1)], seed: None, noise: None };
    c.predict_chunk(req).await.unwrap();
    server.stop().await;
}

/// A client that never reads its answers (an HTTP/2 stream window of 0 bytes, so the server can
/// send it no data) holds only its own streams: the model thread predicts its chunks and serves
/// everyone else meanwhile.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_never_reads_stalls_only_itself() {
    let server = start(ServeConfig::default()).await;
    let io = io();
    let stalled = tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr)).unwrap().initial_stream_window_size(Some(0)).connect().await.unwrap();
    let mut slow = Vec::new();
    for seed in 0..16u64 {
        let mut c = PolicyServiceClient::new(stalled.clone());
        let req = PredictChunkRequest { window: vec![observation(&io, 0, 0), observation(&io, 0, 1)], seed: Some(seed), noise: None };
        slow.push(tokio::spawn(async move { c.predict_chunk(req).await }));
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut c = server.client().await;
    let work = async {
        c.reset(ResetRequest { session: "reader".into(), ..Default::default() }).await.unwrap();
        for step in 0..10 {
            let r = c.act(ActRequest { session: "reader".into(), observation: Some(observation(&io, 0, 0)), seed: Some(step) }).await.unwrap().into_inner();
            assert_eq!(r.action.len(), 2);
        }
        c.info(InfoRequest {}).await.unwrap();
    };
    tokio::time::timeout(Duration::from_secs(60), work).await.expect("a reading client is served while another never reads");
    assert!(slow.iter().all(|t| !t.is_finished()), "the non-reading client got its answers: the test did not stall it");
    for t in slow {
        t.abort();
    }
    drop(stalled);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_checkpoint_fails_at_start_naming_the_path() {
    let cfg = ServeConfig { checkpoint: "/nonexistent/model".into(), listen: "127.0.0.1:0".parse().unwrap(), ..Default::default() };
    let e = diffpolicy_serve::serve(cfg, |_, _| {}, async {}).await.unwrap_err();
    assert!(format!("{e:#}").contains("/nonexistent/model"), "{e:#}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jpeg_and_raw_images_are_the_same_input() {
    let server = start(ServeConfig::default()).await;
    let mut c = server.client().await;
    let io = io();
    // The fixture's frame as uint8 HWC, then JPEG-encoded; the raw twin is the JPEG's decoded pixels.
    let chw = values(&io["raw.observation.image"].get(0).get(1));
    let mut hwc = vec![0u8; 96 * 96 * 3];
    for y in 0..96 {
        for x in 0..96 {
            for ch in 0..3 {
                hwc[(y * 96 + x) * 3 + ch] = (chw[(ch * 96 + y) * 96 + x] * 255.0).round() as u8;
            }
        }
    }
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90).encode(&hwc, 96, 96, image::ExtendedColorType::Rgb8).unwrap();
    let decoded = image::load_from_memory(&jpeg).unwrap().into_rgb8().into_raw();
    let with_image = |img: Image| {
        let mut o = observation(&io, 0, 1);
        o.features.insert("observation.image".into(), Value { kind: Some(value::Kind::Image(img)) });
        o
    };
    let raw = Image { height: 96, width: 96, channels: 3, data: decoded, jpeg: vec![] };
    let jpg = Image { height: 96, width: 96, channels: 3, data: vec![], jpeg };
    let noise = Some(f32_tensor(&values(&io["noise"].get(0)), &[16, 2]));
    let chunk = |img: Image| PredictChunkRequest { window: vec![with_image(img.clone()), with_image(img)], seed: None, noise: noise.clone() };
    let a = from_wire(&c.predict_chunk(chunk(raw)).await.unwrap().into_inner().actions.unwrap());
    let b = from_wire(&c.predict_chunk(chunk(jpg)).await.unwrap().into_inner().actions.unwrap());
    // The same pixels through the same computation in one process: the same bits on any CPU.
    assert_eq!(a, b, "JPEG and its decoded pixels give the same chunk");
    server.stop().await;
}

/// The soak in short form: 4 closed-loop clients for 3 s with a fifth of their requests bad on
/// purpose, beside connections that vanish mid-call and half-open ones. Every good request is
/// answered, every bad one refused with INVALID_ARGUMENT or NOT_FOUND, and the server still
/// answers afterwards (the 10-minute, 32-client figures are in docs/RELIABILITY.md).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_soak_with_bad_requests_and_vanishing_clients_holds() {
    let opts = diffpolicy_serve::bench::BenchOptions {
        server: ServeConfig { checkpoint: checkpoint(), threads: Some(1), ..Default::default() },
        requests: 5,
        warmup: 1,
        clients: 4,
        duration: Duration::from_secs(3),
        bad_fraction: 0.2,
        abusers: 1,
    };
    let report = diffpolicy_serve::bench::run(&opts).await.unwrap();
    let load = report.load.expect("the load ran");
    assert!(load.errors_by_code.is_empty(), "good requests failed: {:?} (first: {:?})", load.errors_by_code, load.first_error);
    assert!(load.requests > 0, "no good request answered");
    let bad: usize = load.bad_sent.values().sum();
    assert!(bad > 0, "no bad request was sent");
    assert_eq!(load.bad_by_code.values().sum::<usize>(), bad);
    for code in load.bad_by_code.keys() {
        assert!(code == "InvalidArgument" || code == "NotFound", "a bad request got {code}: {:?}", load.bad_by_code);
    }
    assert!(load.vanished_calls > 0 && load.half_open_connections > 0, "the abuser ran: {load:?}");
    assert!(load.alive_after, "the server answers after the soak");
}
