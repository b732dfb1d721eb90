//! Copies the first N episodes of a replay buffer into a new store, episode by episode, with the
//! incremental writer (all `data/*` arrays, whatever their dtype).
//!
//! `cargo run --release -p diffpolicy-replay-buffer --example copy_episodes SRC DST [N] [CHUNK_LEN_HINT]`
use diffpolicy_replay_buffer::{
    Column, Dtype, Field, ReplayBuffer, ReplayBufferWriter, WriterOptions,
};

enum Owned {
    U8(Vec<u8>),
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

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
            let col = match info.dtype {
                Dtype::U8 => Owned::U8(src.read_episode(k, ep)?),
                Dtype::I64 => Owned::I64(src.read_episode(k, ep)?),
                Dtype::F32 => Owned::F32(src.read_episode(k, ep)?),
                Dtype::F64 => Owned::F64(src.read_episode(k, ep)?),
            };
            cols.push((
                k.trim_start_matches("data/").to_string(),
                info.shape[1..].to_vec(),
                col,
            ));
        }
        let fields: Vec<Field<'_>> = cols
            .iter()
            .map(|(k, rs, c)| {
                let data = match c {
                    Owned::U8(v) => Column::U8(v),
                    Owned::I64(v) => Column::I64(v),
                    Owned::F32(v) => Column::F32(v),
                    Owned::F64(v) => Column::F64(v),
                };
                Field::new(k, rs, data)
            })
            .collect();
        w.append_episode(&fields)?;
    }
    let out = w.finish()?;
    println!("wrote {} episodes to {}", n, out.display());
    Ok(())
}
