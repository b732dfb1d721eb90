//! Commands over training runs and their checkpoints (`eval`, `compare`, `inspect`, `train
//! --dataset`), and the helpers they share.
use super::*;

pub(crate) fn default_eval_dir(checkpoint: &Path) -> PathBuf {
    // run/checkpoints/latest.safetensors -> run/eval
    checkpoint.parent().and_then(Path::parent).map(|p| p.join("eval")).unwrap_or_else(|| PathBuf::from("eval"))
}

pub(crate) fn load_for_eval(checkpoint: &Path, ema: bool, sampler: Option<Sampling>) -> anyhow::Result<(diffpolicy::policy::Policy, RunConfig)> {
    let (mut policy, mut cfg, _) = saved::load_policy(checkpoint, ema)?;
    if let Some(s) = sampler {
        cfg.apply_sampling(&mut policy, &s)?;
    }
    Ok((policy, cfg))
}

pub(crate) fn inspect(path: &Path, list: bool) -> anyhow::Result<()> {
    if path.extension().is_some_and(|e| e == "ckpt") {
        return inspect_ckpt(path, list);
    }
    let ck = Checkpoint::load(path)?;
    let (cfg, state) = saved::read_header(&ck, path)?;
    let model: i64 = ck.tensors.iter().filter(|(k, _)| diffpolicy::policy::checkpoint::is_policy_weight(k)).map(|(_, t)| t.numel() as i64).sum();
    println!("checkpoint  {}", path.display());
    println!("policy      {}  (T={}, T_o={}, T_e={})", cfg.policy.kind.name(), cfg.policy.horizon, cfg.policy.n_obs_steps, cfg.policy.n_action_steps);
    println!("step        {} of {}", state.step, cfg.train.steps);
    println!("parameters  {model}");
    println!("data        {} ({} episodes; obs {} / action {})", state.data_origin, state.n_episodes, state.obs_dim, state.action_dim);
    println!("config hash {}", cfg.hash()?);
    if list {
        for (k, t) in &ck.tensors {
            println!("  {k:70} {:?} {:?}", t.size(), t.kind());
        }
    }
    println!("\n# resolved config\n{}", cfg.to_toml()?);
    Ok(())
}

/// `inspect` of a diffusion_policy `.ckpt`, read by the restricted unpickler (nothing in the file
/// runs): the policy, the state dict taken, its tensors, the training step.
fn inspect_ckpt(path: &Path, list: bool) -> anyhow::Result<()> {
    let ck = diffpolicy_torch_ckpt::TorchCheckpoint::open(path)?;
    let p = diffpolicy::interop::dp_ckpt::read_payload(ck.root(), &path.display().to_string()).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let get = |ptr: &str| p.cfg.pointer(ptr).map_or("?".to_string(), |v| v.to_string());
    let numel: usize = p.tensors.iter().map(|(_, t)| t.shape.iter().product::<usize>()).sum();
    println!("checkpoint  {} (diffusion_policy workspace .ckpt, read without running code)", path.display());
    println!("policy      {}  (horizon {}, n_obs_steps {}, n_action_steps {})", get("/policy/_target_"), get("/policy/horizon"), get("/policy/n_obs_steps"), get("/policy/n_action_steps"));
    println!("weights     state_dicts.{}: {} tensors, {numel} values", p.state_dict, p.tensors.len());
    println!("step        global_step {}, epoch {}", get("/_converted/global_step"), get("/_converted/epoch"));
    if list {
        for (k, t) in &p.tensors {
            println!("  {k:70} {:?} {:?}", t.shape, t.storage.dtype);
        }
    }
    Ok(())
}

/// Points `cfg` at the dataset at `path`, detecting its layout: a LeRobot root (meta/info.json)
/// becomes task `lerobot`, a zarr replay buffer (.zgroup) task `pusht_lowdim` (`pusht_image`
/// when the policy has `[policy.image]`).
pub(crate) fn use_dataset(cfg: &mut diffpolicy::config::RunConfig, path: &std::path::Path, eval: bool) -> anyhow::Result<()> {
    if path.join("meta").join("info.json").is_file() {
        anyhow::ensure!(!eval, "--eval: a LeRobot dataset comes with no simulator to evaluate in");
        cfg.task.name = TaskName::Lerobot;
        if cfg.train.eval_every > 0 {
            eprintln!("note: {} is a LeRobot dataset, which has no simulator: in-loop evaluation is off", path.display());
            cfg.train.eval_every = 0;
        }
    } else if path.join(".zgroup").is_file() {
        // Push-T from a replay buffer: keypoints, or the camera for a visuomotor preset.
        cfg.task.name = if cfg.policy.image.is_some() { TaskName::PushtImage } else { TaskName::PushtLowdim };
    } else {
        anyhow::bail!("--dataset {}: neither a LeRobot dataset (no meta/info.json) nor a zarr replay buffer (no .zgroup)", path.display());
    }
    cfg.task.dataset = path.display().to_string();
    cfg.validate()?;
    Ok(())
}

/// `diffpolicy eval`'s flags besides the checkpoint and the output folder.
pub(crate) struct EvalFlags {
    pub(crate) episodes: Option<usize>,
    pub(crate) seed: Option<u64>,
    pub(crate) inference_steps: Option<NonZeroUsize>,
    pub(crate) sampler: Option<Sampling>,
    pub(crate) no_ema: bool,
    pub(crate) overrides: Vec<String>,
    pub(crate) threads: Option<Threads>,
    pub(crate) runtime: crate::args::RuntimeArgs,
}

/// `diffpolicy eval`: the checkpoint's closed-loop evaluation on its task (`eval.*` overrides only).
pub(crate) fn eval(checkpoint: &Path, out: Option<PathBuf>, flags: EvalFlags) -> anyhow::Result<()> {
    let EvalFlags { episodes, seed, inference_steps, sampler, no_ema, overrides, threads, runtime } = flags;
    if let Some(n) = threads {
        set_threads(n);
    }
    let (mut policy, mut cfg) = load_for_eval(checkpoint, !no_ema, sampler)?;
    let selection = diffpolicy::policy::RuntimeSelection { ema: !no_ema, ..runtime.selection(threads.map_or(0, |n| n.get())) };
    eprintln!("inference on the {}", policy.select_runtime(checkpoint, &selection)?);
    if let Some(bad) = overrides.iter().find(|o| !o.starts_with("eval.")) {
        anyhow::bail!("--set {bad}: eval only changes evaluation settings (eval.*)");
    }
    if overrides.iter().any(|o| o.starts_with("eval.camera.")) && cfg.eval.camera.is_none() {
        // Start the evaluation camera from the training camera, then move it.
        cfg.eval.camera = Some(cfg.task.point_cloud.clone().unwrap_or_default().camera);
    }
    cfg = cfg.with_overrides(&overrides)?;
    cfg.eval.episodes = episodes.unwrap_or(cfg.eval.episodes);
    cfg.eval.seed = seed.unwrap_or(cfg.eval.seed);
    cfg.eval.num_inference_steps = inference_steps.map_or(cfg.eval.num_inference_steps, NonZeroUsize::get);
    if cfg.eval.n_action_steps > 0 {
        policy.set_action_steps(cfg.eval.n_action_steps).context("--set eval.n_action_steps")?;
    }
    let out = out.unwrap_or_else(|| default_eval_dir(checkpoint));
    let report = diffpolicy::jobs::evaluate_checkpoint(&policy, checkpoint, &out, &cfg, false)?;
    println!("{}; wrote {}", report.summary(), out.join("eval.json").display());
    Ok(())
}

/// `diffpolicy compare`: trains and evaluates each preset (with its `preset:key=value`
/// overrides, or the shared `key=value` ones) and writes the comparison table.
pub(crate) fn compare(presets: &str, samplers: &[Sampling], overrides: &[String], out: &Path) -> anyhow::Result<()> {
    let names: Vec<&str> = presets.split(',').map(str::trim).filter(|n| !n.is_empty()).collect();
    for o in overrides {
        if let Some((preset, _)) = o.split_once(':').filter(|(p, _)| !p.contains('=')) {
            anyhow::ensure!(names.contains(&preset), "--set {o}: `{preset}` is not one of --presets {presets}");
        }
    }
    let mut runs = Vec::new();
    for &name in &names {
        let mine: Vec<String> = overrides
            .iter()
            .filter_map(|o| match o.split_once(':') {
                Some((preset, kv)) if !preset.contains('=') => (preset == name).then(|| kv.to_string()),
                _ => Some(o.clone()),
            })
            .collect();
        runs.push((name.to_string(), RunConfig::preset(name)?.with_overrides(&mine)?));
    }
    let opts = diffpolicy::jobs::comparison::ComparisonOptions { runs, samplers: samplers.to_vec(), quiet: false };
    let rows = diffpolicy::jobs::comparison::run(&opts, out)?;
    println!("\n{}", diffpolicy::jobs::comparison::table(&rows));
    println!("Wrote {0}/summary.md, {0}/summary.json and {0}/scores.png", out.display());
    Ok(())
}

/// What `compare --plan` does with the plan (the flags are exclusive).
pub(crate) enum PlanMode {
    /// Train and evaluate what is unfinished, then summarize.
    Run,
    /// Summarize the finished evaluations.
    SummaryOnly,
    /// Measure each row's cost with N training steps.
    Estimate(NonZeroUsize),
    /// Re-time the finished rows' final checkpoints.
    Latency,
}

impl PlanMode {
    pub(crate) fn new(summary_only: bool, estimate: Option<NonZeroUsize>, latency: bool) -> Self {
        match (summary_only, estimate, latency) {
            (_, Some(n), _) => PlanMode::Estimate(n),
            (_, _, true) => PlanMode::Latency,
            (true, _, _) => PlanMode::SummaryOnly,
            _ => PlanMode::Run,
        }
    }
}

/// `diffpolicy compare --plan`: the paper's protocol over a plan's rows and seeds.
pub(crate) fn compare_plan(plan_path: &Path, only: &[String], mode: PlanMode, overrides: &[String], out: Option<PathBuf>) -> anyhow::Result<()> {
    use diffpolicy::jobs::paper_protocol as protocol;
    let (name, plan) = protocol::Plan::resolve(plan_path)?;
    let out = out.unwrap_or_else(|| Path::new("runs/compare").join(name));
    let (only, overrides) = (only.to_vec(), overrides.to_vec());
    let cells = match mode {
        PlanMode::Estimate(steps) => {
            let costs = protocol::estimate(&plan, &out, &overrides, &only, steps.get(), false)?;
            println!("total {:.1} hours; wrote {}/estimate.md", costs.iter().map(|c| c.hours).sum::<f64>(), out.display());
            return Ok(());
        }
        PlanMode::Latency => protocol::remeasure_latency(&plan, &out, &overrides, &only)?,
        PlanMode::Run | PlanMode::SummaryOnly => {
            let summary_only = matches!(mode, PlanMode::SummaryOnly);
            protocol::run(&protocol::Options { plan: plan.clone(), out: out.clone(), overrides, only, summary_only, quiet: false })?
        }
    };
    println!("\n{}", protocol::table(&plan, &cells));
    println!("Wrote {0}/summary.md, {0}/summary.json and {0}/curves.png", out.display());
    Ok(())
}
