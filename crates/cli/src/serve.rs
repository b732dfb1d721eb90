//! `diffpolicy serve`: flags to a validated `ServeConfig`, and the server until Ctrl-C.
use super::*;

pub(crate) fn serve(mut a: ServeArgs) -> anyhow::Result<()> {
    a.execution.settle_runtime(&mut a.runtime);
    // Checked before Duration::from_secs_f64, which panics on a negative or NaN value; the rest
    // is checked by ServeConfig::validate.
    anyhow::ensure!(a.batch_wait_ms >= 0.0 && a.batch_wait_ms.is_finite(), "--batch-wait-ms {}: must be a non-negative number", a.batch_wait_ms);
    let cfg = diffpolicy_serve::ServeConfig {
        checkpoint: a.checkpoint,
        listen: a.listen,
        num_inference_steps: a.steps.map(NonZeroUsize::get),
        sampler: a.sampler,
        max_batch: a.max_batch,
        batch_wait: std::time::Duration::from_secs_f64(a.batch_wait_ms / 1000.0),
        max_queue: a.max_queue,
        max_sessions: a.max_sessions,
        max_message_bytes: a.max_message_bytes,
        temporal_ensemble: a.temporal_ensemble,
        execution: diffpolicy::policy::Execution {
            strategy: diffpolicy::policy::Strategy::parse(a.execution.execution.as_deref().unwrap_or("sync"))?,
            delay: a.execution.delay_steps.unwrap_or(0),
        },
        seed: a.seed,
        threads: a.threads.map(|n| n.get()),
        runtime: a.runtime.selection(a.threads.map_or(0, |n| n.get())),
        auth_token_file: a.auth_token_file,
        tls: a.tls_cert.zip(a.tls_key).map(|(cert, key)| diffpolicy_serve::TlsFiles { cert, key }),
        ..Default::default()
    };
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(diffpolicy_serve::serve(
        cfg,
        |addr, info| {
            let feats: Vec<String> = info.features.iter().map(|f| format!("{} {:?} {}", f.key, f.shape, f.dtype)).collect();
            println!("serving {} ({}), {} steps per chunk; features: {}", info.policy, info.format, info.num_inference_steps, feats.join(", "));
            println!("listening on {addr}");
        },
        diffpolicy_serve::service::shutdown_signal(),
    ))?;
    println!("server stopped");
    Ok(())
}
