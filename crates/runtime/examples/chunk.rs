//! Times batch-1 chunks of a checkpoint on the native runtime alone (for profiling):
//! `cargo run --release -p diffpolicy-runtime --example chunk -- CKPT [STEPS] [PRECISION] [THREADS] [CALLS] [BATCH]`;
//! `DIFFPOLICY_KERNEL_PATH=avx512|avx2+fma|portable` picks a slower kernel path than the CPU's best.
use diffpolicy_runtime::policy::{GaussianNoise, LoadOptions, NativePolicy};
use diffpolicy_runtime::{Backend, Precision};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).ok_or("usage: chunk CKPT [STEPS] [PRECISION] [THREADS] [CALLS]")?;
    let steps = args.get(2).map_or(Ok(10), |s| s.parse())?;
    let precision = Precision::parse(args.get(3).map_or("f32", |s| s.as_str())).ok_or("precision: f32, bf16 or int8")?;
    let threads = args.get(4).map_or(Ok(1), |s| s.parse())?;
    let calls: usize = args.get(5).map_or(Ok(50), |s| s.parse())?;
    let b: usize = args.get(6).map_or(Ok(1), |s| s.parse())?;
    let policy = NativePolicy::load(path.as_ref(), &LoadOptions { precision, backend: Backend::Native, threads, prefer_ema: true })?;
    let obs = vec![0.0f32; b * policy.n_obs_steps * policy.obs_dim];
    let images = policy.gray_frames().map(|f| f.repeat(b));
    let mut noise = GaussianNoise::new(0);
    let mut times = Vec::with_capacity(calls);
    for _ in 0..calls {
        let t0 = std::time::Instant::now();
        std::hint::black_box(policy.predict_action_images(&obs, images.as_deref(), b, steps, &mut |z: &mut [f32]| noise.fill(z))?);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    println!("{}", diffpolicy_runtime::cpu::CpuFeatures::detect().describe());
    println!("{steps} steps, batch {b}, {} weights, {threads} threads: median {:.2} ms per chunk, min {:.2}", precision.name(), times[calls / 2], times[0]);
    Ok(())
}
