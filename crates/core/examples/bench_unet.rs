//! Times the Push-T low-dim ConditionalUnet1D in Rust (tch) and in PyTorch eager, side by side.
//!
//! ```text
//! cargo run --release -p diffpolicy --example bench_unet -- [--rounds N] [--reps N] [--warmup N]
//!     [--train-reps N] [--train-warmup N] [--dsed 128|256] [--threads N] [--skip-train] [--cpu-time]
//!     [--no-python | --python PATH] [--script python/bench_unet.py] [--json OUT.json]
//! ```
use diffpolicy::bench::{run_unet_bench, BenchOptions};

fn main() -> anyhow::Result<()> {
    let mut o = BenchOptions::default();
    let mut json_out = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = |name: &str| args.next().ok_or_else(|| anyhow::anyhow!("{name} needs a value"));
        match a.as_str() {
            "--rounds" => o.rounds = val(&a)?.parse()?,
            "--reps" => o.reps = val(&a)?.parse()?,
            "--warmup" => o.warmup = val(&a)?.parse()?,
            "--train-reps" => o.train_reps = val(&a)?.parse()?,
            "--train-warmup" => o.train_warmup = val(&a)?.parse()?,
            "--dsed" => o.dsed = val(&a)?.parse()?,
            "--threads" => o.threads = val(&a)?.parse()?,
            "--skip-train" => o.skip_train = true,
            "--cpu-time" => o.cpu_time = true,
            "--no-python" => o.python = None,
            "--python" => o.python = Some(val(&a)?.into()),
            "--script" => o.script = val(&a)?.into(),
            "--json" => json_out = Some(val(&a)?),
            other => anyhow::bail!("unknown argument {other:?}"),
        }
    }
    let report = run_unet_bench(&o)?;
    print!("{}", report.table());
    if let Some(p) = json_out {
        std::fs::write(&p, serde_json::to_string_pretty(&report)?)?;
        println!("wrote {p}");
    }
    Ok(())
}
