//! Copies the first N episodes of a replay buffer into a new store, episode by episode, with the
//! incremental writer (all `data/*` arrays, whatever their dtype).
//!
//! `cargo run --release -p diffpolicy-replay-buffer --example copy_episodes SRC DST [N] [CHUNK_LEN_HINT]`
use diffpolicy_replay_buffer::{Field, ReplayBuffer, ReplayBufferWriter, WriterOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: copy_episodes SRC DST [N] [CHUNK_LEN_HINT]");
        std::process::exit(2);
    }
    let src = ReplayBuffer::open(&args[1])?;
    let n: usize = args
        .get(3)
        .and_then(|s| s.parse().ok())
        .unwrap_or(src.n_episodes())
        .min(src.n_episodes());
    let hint: Option<u64> = args.get(4).and_then(|s| s.parse().ok());
    let opts = WriterOptions {
        overwrite: true,
        chunk_len_hint: hint,
        ..WriterOptions::default()
    };
    let mut w = ReplayBufferWriter::create(&args[2], opts)?;
    let keys: Vec<String> = src.data_keys().iter().map(|s| s.to_string()).collect();
    for ep in 0..n {
        let mut cols = Vec::new();
        for k in &keys {
            let info = src.info(k)?;
            let col = src.read_rows_column(k, src.episode_range(ep)?)?;
            cols.push((
                k.trim_start_matches("data/").to_string(),
                info.shape[1..].to_vec(),
                col,
            ));
        }
        let fields: Vec<Field<'_>> = cols
            .iter()
            .map(|(k, rs, c)| Field::new(k, rs, c.as_column()))
            .collect();
        w.append_episode(&fields)?;
    }
    let out = w.finish()?;
    println!("wrote {} episodes to {}", n, out.display());
    Ok(())
}
