//! Sessions of `diffpolicy serve` under an inference delay (`Reset`'s `execution` and
//! `delay_steps`; crates/serve/src/session.rs), on a tiny diffusion checkpoint of ours trained
//! here (so the test lives above both the server and training): every strategy executes exactly the actions
//! the in-process receding horizon executes from the same per-step seeds, whatever the timing of
//! the calls; with no delay `rtc` is `sync` bit for bit; chunks are requested `delay` steps early;
//! and executions the policy cannot run are refused naming the field.
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use diffpolicy::policy::{Execution, RecedingHorizon, Strategy};
use diffpolicy_serve::batcher::PerItemNoise;
use diffpolicy_serve::proto::policy_service_client::PolicyServiceClient;
use diffpolicy_serve::proto::{value, ActRequest, DType, Observation, ResetRequest, Tensor as WireTensor, Value};
use diffpolicy_serve::ServeConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tonic::transport::Channel;
use tonic::Code;

const STEPS: usize = 8;
const EPISODE: usize = 30;

/// A diffusion checkpoint on Push-T keypoints (T_o 2, horizon 16, T_e 8), 3 steps of training.
fn tiny_checkpoint(dir: &Path) -> PathBuf {
    diffpolicy::jobs::tiny_checkpoint(dir, "pusht-dp-cpu", &["policy.unet.down_dims=[8, 16]", "policy.unet.diffusion_step_embed_dim=8"]).unwrap()
}

struct Running {
    addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
}

impl Running {
    async fn client(&self) -> PolicyServiceClient<Channel> {
        PolicyServiceClient::connect(format!("http://{}", self.addr)).await.unwrap()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }
}

async fn start(cfg: ServeConfig) -> Running {
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (bound_tx, bound_rx) = tokio::sync::oneshot::channel();
    let cfg = ServeConfig { listen: "127.0.0.1:0".parse().unwrap(), threads: Some(1), num_inference_steps: Some(STEPS), ..cfg };
    tokio::spawn(diffpolicy_serve::serve(
        cfg,
        move |addr, _| {
            let _ = bound_tx.send(addr);
        },
        async move {
            let _ = stopped.await;
        },
    ));
    Running { addr: bound_rx.await.expect("the server bound an address"), stop: Some(stop) }
}

/// The stand-in observation of step k (20 keypoint coordinates in Push-T's pixel range).
fn obs(k: usize, dim: usize) -> Vec<f32> {
    (0..dim).map(|j| 256.0 + 150.0 * ((0.07 * k as f32) + j as f32).sin()).collect()
}

fn wire(v: &[f32]) -> Observation {
    let t = WireTensor { shape: vec![v.len() as i64], dtype: DType::DtypeFloat32 as i32, data: v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    Observation { features: BTreeMap::from([("obs".to_string(), Value { kind: Some(value::Kind::Tensor(t)) })]) }
}

fn seed(k: usize) -> u64 {
    1000 + k as u64
}

/// One episode through a session: the actions and, per call, whether it requested a chunk early.
async fn episode(c: &mut PolicyServiceClient<Channel>, name: &str, execution: &str, delay: Option<u32>, pause: Duration) -> (Vec<Vec<f32>>, Vec<bool>) {
    c.reset(ResetRequest { session: name.into(), execution: execution.into(), delay_steps: delay }).await.unwrap();
    let (mut actions, mut requested) = (Vec::new(), Vec::new());
    for k in 0..EPISODE {
        let r = c.act(ActRequest { session: name.into(), observation: Some(wire(&obs(k, 20))), seed: Some(seed(k)) }).await.unwrap().into_inner();
        actions.push(r.action);
        requested.push(r.requested);
        tokio::time::sleep(pause).await;
    }
    (actions, requested)
}

/// The same episode in process: the runner with the same per-step seeds.
fn in_process(checkpoint: &Path, execution: Execution) -> Vec<Vec<f32>> {
    let (policy, _) = diffpolicy::policy::checkpoint::load_policy(checkpoint, true).unwrap();
    let mut rh = RecedingHorizon::new(1, &policy);
    rh.set_execution(&policy, execution).unwrap();
    rh.reset(0, &obs(0, policy.obs_dim));
    let mut out = Vec::new();
    for k in 0..EPISODE {
        if k > 0 {
            rh.observe(0, &obs(k, policy.obs_dim));
        }
        let mut noise = PerItemNoise { rngs: vec![ChaCha8Rng::seed_from_u64(seed(k))], first: None };
        out.push(rh.act(&policy, &[true], STEPS, &mut noise).unwrap()[0].clone().unwrap());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_execute_what_the_in_process_runner_executes() {
    let dir = tempfile::tempdir().unwrap();
    let ck = tiny_checkpoint(dir.path());
    let server = start(ServeConfig { checkpoint: ck.clone(), ..Default::default() }).await;
    let mut c = server.client().await;
    let (sync, _) = episode(&mut c, "sync", "sync", Some(0), Duration::ZERO).await;
    assert_eq!(sync, in_process(&ck, Execution::default()), "sync");
    // No delay: every strategy is sync, bit for bit.
    for name in ["async", "rtc", "rtc-inpaint"] {
        assert_eq!(episode(&mut c, name, name, Some(0), Duration::ZERO).await.0, sync, "{name} with no delay");
    }
    for (name, d) in [("async", 2usize), ("rtc", 2), ("rtc-step", 3), ("rtc-inpaint", 3)] {
        let strategy = Strategy::parse(name).unwrap();
        let want = in_process(&ck, Execution { strategy, delay: d });
        // Back-to-back calls (each early chunk is waited for) and paced ones (it arrives first).
        let (fast, requested) = episode(&mut c, &format!("{name}-fast"), name, Some(d as u32), Duration::ZERO).await;
        let (paced, _) = episode(&mut c, &format!("{name}-paced"), name, Some(d as u32), Duration::from_millis(30)).await;
        assert_eq!(fast, want, "{name} d={d}, back to back");
        assert_eq!(paced, want, "{name} d={d}, paced");
        assert_ne!(fast, sync, "{name} d={d} differs from sync");
        // Requested T_e − d steps into the first chunk, then every T_e steps.
        let at: Vec<usize> = requested.iter().enumerate().filter(|(_, &r)| r).map(|(k, _)| k).collect();
        assert_eq!(at, (0..).map(|i| 8 - d + 8 * i).take_while(|&k| k < EPISODE).collect::<Vec<_>>(), "{name} d={d}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_servers_default_execution_and_bad_ones() {
    let dir = tempfile::tempdir().unwrap();
    let ck = tiny_checkpoint(dir.path());
    let server = start(ServeConfig { checkpoint: ck.clone(), execution: Execution { strategy: Strategy::Async, delay: 2 }, ..Default::default() }).await;
    let mut c = server.client().await;
    let info = c.info(diffpolicy_serve::proto::InfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.execution.as_str(), info.delay_steps), ("async", 2));
    let (actions, requested) = episode(&mut c, "default", "", None, Duration::ZERO).await;
    assert_eq!(actions, in_process(&ck, Execution { strategy: Strategy::Async, delay: 2 }));
    assert!(requested[6] && requested[14], "{requested:?}");
    for (execution, delay, field) in [("warp", Some(1), "execution"), ("rtc", Some(8), "delay_steps"), ("async", Some(99), "delay_steps")] {
        let e = c.reset(ResetRequest { session: "bad".into(), execution: execution.into(), delay_steps: delay }).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{execution} {delay:?}: {e}");
        assert!(e.message().starts_with(field), "{execution} {delay:?}: {}", e.message());
    }
    // The server goes on serving the session it had.
    c.act(ActRequest { session: "default".into(), observation: Some(wire(&obs(0, 20))), seed: None }).await.unwrap();
    // A default the policy cannot run fails at start, naming the flag.
    let cfg = ServeConfig { checkpoint: ck, listen: "127.0.0.1:0".parse().unwrap(), execution: Execution { strategy: Strategy::Async, delay: 9 }, ..Default::default() };
    let e = diffpolicy_serve::serve(cfg, |_, _| {}, async {}).await.unwrap_err();
    assert!(format!("{e:#}").contains("--delay-steps 9"), "{e:#}");
}
