//! A tiny zarr v2 reader for the test data (`data/state`, `data/action`, `meta/episode_ends` of
//! pusht_expert_v0.zarr): C-order arrays of `<f4`/`<i8`, compressor Blosc (zstd, bit shuffle),
//! read chunk by chunk. Only what these tests need; the real reader is crates/replay-buffer.
use std::path::Path;

fn le_u32(b: &[u8], at: usize) -> usize {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]]) as usize
}

/// Decodes one Blosc 1.x frame.
pub fn blosc_decode(src: &[u8]) -> Vec<u8> {
    let flags = src[2];
    let typesize = src[3] as usize;
    let nbytes = le_u32(src, 4);
    let blocksize = le_u32(src, 8);
    if flags & 0x2 != 0 {
        return src[16..16 + nbytes].to_vec();
    }
    assert!(src[2] >> 5 == 4, "only the zstd codec is supported (flags {flags:#x})");
    let nblocks = nbytes.div_ceil(blocksize);
    let mut out = vec![0u8; nbytes];
    for j in 0..nblocks {
        let bsize = if j + 1 == nblocks && !nbytes.is_multiple_of(blocksize) { nbytes % blocksize } else { blocksize };
        let mut off = le_u32(src, 16 + 4 * j);
        let split = flags & 0x10 == 0 && bsize % typesize == 0;
        let nstreams = if split { typesize } else { 1 };
        let neblock = bsize / nstreams;
        let mut tmp = Vec::with_capacity(bsize);
        for _ in 0..nstreams {
            let cb = le_u32(src, off);
            off += 4;
            let data = &src[off..off + cb];
            off += cb;
            if cb == neblock {
                tmp.extend_from_slice(data);
            } else {
                let d = zstd::bulk::decompress(data, neblock).expect("zstd");
                assert_eq!(d.len(), neblock);
                tmp.extend_from_slice(&d);
            }
        }
        let dst = &mut out[j * blocksize..j * blocksize + bsize];
        // Blosc format version 2 (header byte 0) bit-shuffles a block only when its element count
        // is a multiple of 8, and copies it verbatim otherwise.
        let v2_plain = src[0] == 2 && !(bsize / typesize).is_multiple_of(8);
        if flags & 0x4 != 0 && typesize > 0 && !v2_plain {
            bitunshuffle(&tmp, dst, typesize);
        } else if flags & 0x1 != 0 && typesize > 1 {
            let n = bsize / typesize;
            for i in 0..n {
                for b in 0..typesize {
                    dst[i * typesize + b] = tmp[b * n + i];
                }
            }
            dst[n * typesize..].copy_from_slice(&tmp[n * typesize..]);
        } else {
            dst.copy_from_slice(&tmp);
        }
    }
    out
}

/// Inverse of bitshuffle's `bshuf_trans_bit_elem` over the largest multiple of 8 elements;
/// trailing bytes are stored unshuffled (blosc's convention).
fn bitunshuffle(src: &[u8], dst: &mut [u8], s: usize) {
    let n_all = src.len() / s;
    let n = n_all - n_all % 8;
    for x in dst[..n * s].iter_mut() {
        *x = 0;
    }
    for j in 0..s {
        for b in 0..8 {
            let row = j * 8 + b;
            for i in 0..n {
                let bit_index = row * n + i;
                let bit = (src[bit_index / 8] >> (bit_index % 8)) & 1;
                dst[i * s + j] |= bit << b;
            }
        }
    }
    dst[n * s..].copy_from_slice(&src[n * s..]);
}

/// A decoded array: shape and raw little-endian bytes.
pub struct Array {
    pub shape: Vec<usize>,
    pub dtype: String,
    pub bytes: Vec<u8>,
}

/// Reads a whole zarr v2 array (all chunks) from `dir`.
pub fn read_array(dir: &Path) -> Array {
    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join(".zarray")).expect(".zarray")).expect("json");
    let shape: Vec<usize> = meta["shape"].as_array().expect("shape").iter().map(|v| v.as_u64().unwrap_or(0) as usize).collect();
    let chunks: Vec<usize> = meta["chunks"].as_array().expect("chunks").iter().map(|v| v.as_u64().unwrap_or(0) as usize).collect();
    let dtype = meta["dtype"].as_str().expect("dtype").to_string();
    let item: usize = dtype[2..].parse().expect("itemsize");
    let row: usize = shape[1..].iter().product::<usize>() * item;
    assert!(chunks[1..] == shape[1..], "only chunking along axis 0 is supported");
    let mut bytes = vec![0u8; shape[0] * row];
    let nchunks = shape[0].div_ceil(chunks[0]);
    for c in 0..nchunks {
        let mut key = c.to_string();
        for _ in 1..shape.len() {
            key.push_str(".0");
        }
        let raw = std::fs::read(dir.join(&key)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(&key).display()));
        let dec = if meta["compressor"].is_null() { raw } else { blosc_decode(&raw) };
        let start = c * chunks[0] * row;
        let end = (start + chunks[0] * row).min(bytes.len());
        bytes[start..end].copy_from_slice(&dec[..end - start]);
    }
    Array { shape, dtype, bytes }
}

impl Array {
    pub fn f32s(&self) -> Vec<f32> {
        assert_eq!(self.dtype, "<f4");
        self.bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    }
    pub fn i64s(&self) -> Vec<i64> {
        assert_eq!(self.dtype, "<i8");
        self.bytes.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect()
    }
}
