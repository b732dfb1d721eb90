//! The bridge against `tests/fake_worker.py` (standard-library Python, trivial dynamics; see
//! its docstring for what it returns and how it is told to misbehave).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use diffpolicy_robomimic::bridge::{
    Bridge, BridgeConfig, BridgeError, InitRequest, Timeouts, WorkerCommand, WorkerErrorKind,
};

fn fake(extra: &[&str]) -> WorkerCommand {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("fake_worker.py");
    WorkerCommand::new("python3")
        .arg(script)
        .args(extra.iter().copied())
}

fn bridge(workers: usize, slots_per_worker: usize, extra: &[&str], timeouts: Timeouts) -> Bridge {
    let config = BridgeConfig {
        command: fake(extra),
        workers,
        slots_per_worker,
        timeouts,
    };
    Bridge::spawn(config).expect("spawn fake workers")
}

fn quick() -> Timeouts {
    Timeouts {
        init: Duration::from_secs(30),
        reset: Duration::from_secs(30),
        step: Duration::from_secs(30),
        close: Duration::from_secs(10),
    }
}

fn f64s(obs: &diffpolicy_robomimic::bridge::Observation, key: &str) -> Vec<f64> {
    obs.get(key)
        .and_then(|a| a.as_f64())
        .unwrap_or_else(|| panic!("no f64 `{key}`"))
        .to_vec()
}

#[test]
fn round_trip_init_reset_step_render_state_close() {
    let mut b = bridge(2, 2, &[], quick());
    assert_eq!(b.num_slots(), 4);
    assert_eq!(b.slots_of(0), [0, 2]);
    let mut request = InitRequest::new("can", true);
    request.cameras = vec!["agentview".into()];
    request.image_size = 8;
    request.video_size = 16;
    let info = b.init(&request).unwrap();
    assert_eq!(info.action_dim, 7);
    assert_eq!(info.robosuite, "fake-1.5.2");
    // `object-state` on the wire is robomimic's `object`.
    assert_eq!(info.obs_keys.get("object"), Some(&vec![3]));
    assert_eq!(info.obs_keys.get("agentview_image"), Some(&vec![8, 8, 3]));

    let seeds = [(3usize, 103u64), (0, 100), (1, 101)];
    let reset = b.reset(&seeds).unwrap().into_result().unwrap();
    // Replies come in request order, whatever worker they came from.
    assert_eq!(
        reset.iter().map(|r| (r.slot, r.seed)).collect::<Vec<_>>(),
        seeds
    );
    for r in &reset {
        assert_eq!(f64s(&r.obs, "object"), [r.seed as f64, 0.0, 0.0]);
        assert_eq!(f64s(&r.obs, "robot0_eef_quat"), [0.0, 0.0, 0.0, 1.0]);
        let image = &r.obs["agentview_image"];
        assert_eq!(image.shape(), [8, 8, 3]);
        let expected: Vec<u8> = (0..192)
            .map(|i| ((r.seed as usize + i) % 256) as u8)
            .collect();
        assert_eq!(image.as_u8(), Some(expected.as_slice()));
    }

    // eef accumulates action[:3]; the first slot crosses x >= 1 on its second step.
    let a3 = [0.6, 0.1, -0.2, 0.0, 0.0, 0.0, 1.0];
    let a0 = [0.25, 0.0, 0.5, 0.1, 0.2, 0.3, -1.0];
    let a1 = [-0.5, 0.125, 0.0, 0.0, 0.0, 0.0, 0.5];
    let mut eef = [[0.0f64; 3]; 3];
    for t in 1..=2 {
        let steps = b
            .step(&[(3, &a3), (0, &a0), (1, &a1)])
            .unwrap()
            .into_result()
            .unwrap();
        for (i, (step, a)) in steps.iter().zip([a3, a0, a1]).enumerate() {
            for d in 0..3 {
                eef[i][d] += a[d];
            }
            assert_eq!(step.slot, seeds[i].0);
            assert_eq!(f64s(&step.obs, "robot0_eef_pos"), eef[i]);
            assert_eq!(
                f64s(&step.obs, "object"),
                [seeds[i].1 as f64, t as f64, eef[i][0]]
            );
            assert_eq!(f64s(&step.obs, "robot0_gripper_qpos"), [a[6], -a[6]]);
            assert_eq!(step.success, eef[i][0] >= 1.0);
            assert_eq!(step.reward, if eef[i][0] >= 1.0 { 1.0 } else { 0.0 });
            assert!(!step.done);
        }
    }
    assert!(eef[0][0] >= 1.0, "the test means slot 3 to succeed");

    let frames = b.render(&[1, 3]).unwrap().into_result().unwrap();
    assert_eq!(frames[0].slot, 1);
    assert_eq!(frames[0].video.shape(), [16, 16, 3]);
    assert_eq!(
        frames[1].video.as_u8().map(|v| v[0]),
        Some(((103 * 7 + 2) % 256) as u8)
    );

    let states = b.state(&[0]).unwrap().into_result().unwrap();
    assert_eq!(
        states[0].states,
        [2.0, eef[1][0], eef[1][1], eef[1][2], 100.0]
    );
    assert_eq!(
        states[0].model_xml,
        "<mujoco model='fake slot 0 seed 100'/>"
    );

    // Usage errors are caught before anything is sent.
    assert!(matches!(
        b.step(&[(0, &a0[..6])]),
        Err(BridgeError::Usage(_))
    ));
    assert!(matches!(
        b.step(&[(0, &a0), (0, &a0)]),
        Err(BridgeError::Usage(_))
    ));
    assert!(matches!(b.render(&[4]), Err(BridgeError::Usage(_))));

    let pids: Vec<u32> = (0..2).map(|w| b.worker(w).unwrap().pid()).collect();
    b.close().unwrap();
    for pid in pids {
        // A closed worker's process is gone (reaped), so /proc has no entry for it.
        assert!(
            !std::path::Path::new(&format!("/proc/{pid}")).exists(),
            "worker {pid} still running"
        );
    }
}

#[test]
fn workers_step_in_parallel() {
    let delay = 0.4;
    let workers = 4;
    let mut b = bridge(workers, 1, &["--step-delay", "0.4"], quick());
    b.init(&InitRequest::new("lift", false)).unwrap();
    let pids: std::collections::BTreeSet<u32> =
        (0..workers).map(|w| b.worker(w).unwrap().pid()).collect();
    assert_eq!(pids.len(), workers);
    b.reset(&[(0, 0), (1, 1), (2, 2), (3, 3)])
        .unwrap()
        .into_result()
        .unwrap();
    let a = [0.0; 7];
    let steps = 3;
    let start = Instant::now();
    for _ in 0..steps {
        let replies = b
            .step(&[(0, &a), (1, &a), (2, &a), (3, &a)])
            .unwrap()
            .into_result()
            .unwrap();
        assert_eq!(replies.len(), 4);
    }
    let elapsed = start.elapsed().as_secs_f64();
    let serial = delay * (steps * workers) as f64;
    assert!(
        elapsed >= delay * steps as f64,
        "{elapsed} s is faster than the workers' own delay"
    );
    assert!(
        elapsed < serial / 2.0,
        "{steps} steps over {workers} workers took {elapsed:.2} s (serial: {serial} s)"
    );
}

#[test]
fn a_crash_mid_episode_names_the_seed_and_the_others_go_on() {
    let mut b = bridge(2, 2, &["--crash-seed", "102", "--crash-at", "3"], quick());
    b.init(&InitRequest::new("square", false)).unwrap();
    let seeds = [(0usize, 100u64), (1, 101), (2, 102), (3, 103)];
    b.reset(&seeds).unwrap().into_result().unwrap();
    let a = [0.1; 7];
    let all = [(0usize, &a[..]), (1, &a[..]), (2, &a[..]), (3, &a[..])];
    for _ in 0..2 {
        b.step(&all).unwrap().into_result().unwrap();
    }
    let replies = b.step(&all).unwrap();
    // Worker 1 (slots 1, 3) answered; worker 0 (slots 0, 2; slot 2 has seed 102) crashed.
    assert_eq!(
        replies.ok.iter().map(|s| s.slot).collect::<Vec<_>>(),
        [1, 3]
    );
    assert_eq!(replies.failed.len(), 1);
    let e = &replies.failed[0];
    assert_eq!(e.worker, 0);
    assert_eq!(e.seeds(), [100, 102]);
    assert!(matches!(e.kind, WorkerErrorKind::Exited { .. }), "{e}");
    assert!(
        e.stderr_tail
            .contains("crashing on purpose at step 3 of slot 2 seed 102"),
        "{e}"
    );
    let message = e.to_string();
    assert!(
        message.contains("simulator worker 0") && message.contains("seed 102"),
        "{message}"
    );
    assert!(!b.slot_is_up(2) && b.slot_is_up(3));

    // The run can go on without worker 0: its slots fail at once, the others step.
    let start = Instant::now();
    let replies = b.step(&all).unwrap();
    assert!(start.elapsed() < Duration::from_secs(5));
    assert_eq!(
        replies.ok.iter().map(|s| s.slot).collect::<Vec<_>>(),
        [1, 3]
    );
    assert!(matches!(
        replies.failed[0].kind,
        WorkerErrorKind::Down { .. }
    ));
    // ...or stop with an error naming the seeds.
    let err = b.step(&all).unwrap().into_result().unwrap_err();
    assert!(err.to_string().contains("slot 2 seed 102"), "{err}");
}

#[test]
fn a_hanging_worker_times_out() {
    let timeouts = Timeouts {
        step: Duration::from_secs(1),
        ..quick()
    };
    let mut b = bridge(1, 2, &["--hang-on", "step"], timeouts);
    b.init(&InitRequest::new("can", false)).unwrap();
    b.reset(&[(0, 7), (1, 8)]).unwrap().into_result().unwrap();
    let a = [0.0; 7];
    let start = Instant::now();
    let replies = b.step(&[(0, &a), (1, &a)]).unwrap();
    let elapsed = start.elapsed();
    assert!(
        elapsed >= Duration::from_secs(1) && elapsed < Duration::from_secs(8),
        "{elapsed:?}"
    );
    assert!(replies.ok.is_empty());
    let e = &replies.failed[0];
    assert!(matches!(e.kind, WorkerErrorKind::Timeout { .. }), "{e}");
    assert_eq!(e.seeds(), [7, 8]);
    assert!(e.stderr_tail.contains("hanging on step on purpose"), "{e}");
    // The hung worker was killed: the bridge drops at once.
    let start = Instant::now();
    drop(b);
    assert!(start.elapsed() < Duration::from_secs(5));
}

#[test]
fn a_garbage_frame_is_a_malformed_frame_error() {
    let mut b = bridge(1, 1, &["--garbage-on", "reset"], quick());
    b.init(&InitRequest::new("lift", false)).unwrap();
    let replies = b.reset(&[(0, 42)]).unwrap();
    let e = &replies.failed[0];
    assert!(matches!(e.kind, WorkerErrorKind::Malformed { .. }), "{e}");
    assert_eq!(e.seeds(), [42]);
    assert!(e.to_string().contains("header is not valid JSON"), "{e}");
    assert!(!b.slot_is_up(0));
}

#[test]
fn an_ok_false_reply_is_reported_and_the_worker_keeps_serving() {
    let mut b = bridge(1, 2, &["--refuse-seed", "5"], quick());
    b.init(&InitRequest::new("transport", false)).unwrap();
    assert_eq!(b.init_info().map(|i| i.action_dim), Some(14));
    let replies = b.reset(&[(0, 4), (1, 5)]).unwrap();
    let e = &replies.failed[0];
    match &e.kind {
        WorkerErrorKind::Refused { cmd, message } => {
            assert_eq!(cmd, "reset");
            assert_eq!(message, "slot 1 seed 5: refused on purpose");
        }
        other => panic!("expected Refused, got {other}"),
    }
    assert_eq!(e.seeds(), [4, 5]);
    assert!(b.slot_is_up(1));
    let ok = b.reset(&[(0, 4), (1, 6)]).unwrap().into_result().unwrap();
    assert_eq!(ok.len(), 2);
    b.close().unwrap();
}

#[test]
fn a_reply_off_the_protocol_is_a_bad_reply_and_the_worker_keeps_serving() {
    let mut b = bridge(1, 1, &["--f32-object"], quick());
    b.init(&InitRequest::new("lift", false)).unwrap();
    let replies = b.reset(&[(0, 9)]).unwrap();
    let e = &replies.failed[0];
    assert!(
        matches!(&e.kind, WorkerErrorKind::BadReply { reason, .. } if reason.contains("`0/object-state` is f32")),
        "{e}"
    );
    assert!(b.slot_is_up(0));
    // Still in step: the next request gets its own reply (the same complaint, not a desync).
    let replies = b.reset(&[(0, 10)]).unwrap();
    assert!(
        matches!(replies.failed[0].kind, WorkerErrorKind::BadReply { .. }),
        "{}",
        replies.failed[0]
    );
    assert_eq!(replies.failed[0].seeds(), [10]);
}

#[test]
fn calls_before_init_or_reset_are_usage_errors() {
    let mut b = bridge(1, 2, &[], quick());
    let a = [0.0; 7];
    assert!(matches!(b.reset(&[(0, 1)]), Err(BridgeError::Usage(_))));
    b.init(&InitRequest::new("lift", false)).unwrap();
    b.reset(&[(0, 1)]).unwrap().into_result().unwrap();
    let err = b.step(&[(0, &a), (1, &a)]).unwrap_err();
    assert!(
        err.to_string().contains("slot 1 has not been reset"),
        "{err}"
    );
    assert!(matches!(b.state(&[1]), Err(BridgeError::Usage(_))));
    assert_eq!(b.step(&[(0, &a)]).unwrap().into_result().unwrap().len(), 1);
}

#[test]
fn a_missing_program_is_a_spawn_error() {
    let config = BridgeConfig {
        command: WorkerCommand::new("/nonexistent/python"),
        workers: 2,
        slots_per_worker: 1,
        timeouts: quick(),
    };
    match Bridge::spawn(config) {
        Err(BridgeError::Workers(errors)) => {
            assert!(
                matches!(errors[0].kind, WorkerErrorKind::Spawn { .. }),
                "{}",
                errors[0]
            );
        }
        other => panic!("expected a spawn error, got {other:?}"),
    }
}

#[test]
fn a_worker_that_dies_at_start_is_reported_at_init() {
    let config = BridgeConfig {
        command: WorkerCommand::new("python3").args([
            "-c",
            "import sys; sys.stderr.write('no robosuite here\\n'); sys.exit(2)",
        ]),
        workers: 1,
        slots_per_worker: 1,
        timeouts: quick(),
    };
    let mut b = Bridge::spawn(config).unwrap();
    let err = b.init(&InitRequest::new("can", false)).unwrap_err();
    let BridgeError::Workers(errors) = &err else {
        panic!("{err}")
    };
    assert!(
        matches!(
            errors[0].kind,
            WorkerErrorKind::Exited { .. } | WorkerErrorKind::Send { .. }
        ),
        "{err}"
    );
    assert!(errors[0].stderr_tail.contains("no robosuite here"), "{err}");
}
