//! The one matrix product every layer of the runtime reduces to: out = A·X (+ bias), with A a
//! weight matrix packed once at load time and X the activations.
//!
//! # Why hand-written
//! At batch 1 the products are skinny (M × K weights against K × N activations with N = B·T, 4 to
//! 16 columns for a policy chunk): the time goes into streaming A, not into arithmetic. The
//! kernels here read A once per block of columns in the precision it is stored in (f32, bf16 or
//! int8 with one scale per output row) and widen it to f32 in registers, so bf16 halves and int8
//! quarters the weights' memory traffic on any AVX2 CPU. The general GEMM crate (`gemm`, which
//! candle uses) is kept beside them as [`Backend::GemmCrate`] so that benchmarks compare both in
//! one run (f32 only: it has no bf16 or int8 weight storage).
//!
//! # Layout
//! A (M × K, row-major as PyTorch stores a Linear's or a flattened Conv1d's weight) is cut into
//! panels of [`MR`] = 16 rows; panel p holds, for each k, the 16 values A[16p + r][k] side by side
//! (zero rows pad the last panel). The micro-kernel keeps a 16 × NR block of the output (NR ≤ 6
//! columns) in 12 AVX registers, and for each k loads the panel's 16 values once and broadcasts
//! NR values of X's row k: 2·NR fused multiply-adds per 2 loads.
//!
//! bf16 weights are stored in pairs of k ([`Store::Bf16`]): 32-bit lanes holding W[r][2q] in the
//! low and W[r][2q + 1] in the high half, which widen to f32 with one shift or one mask, and which
//! are the operand layout of AVX-512 BF16's `vdpbf16ps` on the [`KernelPath::Avx512Bf16`] path.
//!
//! The sums run over k in order, in f32 with fused multiply-adds (libtorch's f32 kernels block
//! and reorder theirs), so the results agree with libtorch to rounding, about 1e-6 relative. The
//! one exception is bf16 on the `avx512+bf16` path: there the activations are rounded to bf16 as
//! well and each pair of k is summed by the hardware's dot product, as PyTorch's own bf16 does.
use rayon::prelude::*;

use crate::cpu::KernelPath;

/// Rows per packed panel.
pub const MR: usize = 16;
/// The widest block of output columns a micro-kernel call keeps in registers.
const NR: usize = 6;
/// The column-block width of packed activations ([`PackedMatrix::matmul_packed_columns`]).
pub const COLUMN_BLOCK: usize = NR;
/// The slice of k a panel is swept in when there are several column blocks (16 KB of f32 weights).
const KC: usize = 256;

/// The multiply-adds below which a product stays on one thread: handing work to the pool costs
/// some microseconds, more than a small product takes (measured with `examples/chunk.rs`).
const PARALLEL_MIN_WORK: usize = 1 << 22;

/// How the weights are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32, as trained.
    F32,
    /// bfloat16 (round to nearest even), widened to f32 for the arithmetic.
    Bf16,
    /// int8 weight-only quantization: symmetric, one f32 scale per output row (per channel),
    /// q = round(w / s), s = max|w_row| / 127; widened to f32, the scale applied to the sums.
    Int8,
}

impl Precision {
    /// The name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Int8 => "int8",
        }
    }

    /// Parses `f32`, `bf16` or `int8`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "f32" => Some(Precision::F32),
            "bf16" => Some(Precision::Bf16),
            "int8" => Some(Precision::Int8),
            _ => None,
        }
    }
}

/// Which implementation computes the products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// The micro-kernels of this file (any precision).
    Native,
    /// The `gemm` crate on the f32 weights (for comparison).
    GemmCrate,
}

/// How products run: the kernel path, the backend and the worker threads.
#[derive(Debug)]
pub struct Exec {
    pub path: KernelPath,
    pub backend: Backend,
    threads: usize,
    pool: Option<rayon::ThreadPool>,
}

impl Exec {
    /// An executor on the best path of this CPU with `threads` workers (0: the available cores).
    pub fn new(threads: usize, backend: Backend) -> Self {
        let threads = if threads == 0 { std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) } else { threads };
        // A pool of our own, so that the runtime's threads do not depend on (or fight) a global
        // rayon pool of the embedding program. Building it fails only when the OS refuses threads;
        // the products then run on the calling thread.
        let pool = if threads > 1 { rayon::ThreadPoolBuilder::new().num_threads(threads).build().ok() } else { None };
        Self { path: crate::cpu::CpuFeatures::detect().best_path(), backend, threads, pool }
    }

    /// The same executor forced onto `path` (tests and benchmarks compare the paths); a path this
    /// CPU lacks leaves the executor on its own.
    pub fn with_path(mut self, path: KernelPath) -> Self {
        if crate::cpu::CpuFeatures::detect().supports(path) {
            self.path = path;
        }
        self
    }

    /// The number of worker threads.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `f` on the pool (or here, single-threaded).
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            Some(p) => p.install(f),
            None => f(),
        }
    }
}

/// The packed weights. F32 and Int8: `[panel][k][MR]`. Bf16: `[panel][⌈k/2⌉][MR][2]`, the two
/// k of a pair side by side (zero past K).
#[derive(Debug, Clone)]
enum Store {
    F32(Vec<f32>),
    Bf16(Vec<u16>),
    Int8 { q: Vec<i8>, scale: Vec<f32> },
}

impl Store {
    /// The element offset of panel p's k-row k0 (k0 even for bf16: the slices start at multiples
    /// of [`KC`]).
    fn offset(&self, p: usize, k: usize, k0: usize) -> usize {
        match self {
            Store::Bf16(_) => (p * k.div_ceil(2) + k0 / 2) * MR * 2,
            _ => (p * k + k0) * MR,
        }
    }
}

/// Where a panel reads X from.
#[derive(Clone, Copy)]
enum XSource<'a> {
    /// X itself, row-major K × N.
    Plain(&'a [f32]),
    /// Column blocks `[block][k][NR]`.
    Blocks(&'a [f32]),
    /// Column blocks of bf16 pairs `[block][⌈k/2⌉][NR]` (the `vdpbf16ps` path).
    Bf16Pairs(&'a [u32]),
}

/// A weight matrix packed for the micro-kernels, with an optional bias per row.
#[derive(Debug, Clone)]
pub struct PackedMatrix {
    m: usize,
    k: usize,
    store: Store,
    /// The row-major f32 matrix, kept only for [`Backend::GemmCrate`].
    plain: Option<Vec<f32>>,
    bias: Option<Vec<f32>>,
}

/// f32 → bf16 with round-to-nearest-even (as PyTorch's `.to(torch.bfloat16)`); NaN stays NaN.
pub fn f32_to_bf16(v: f32) -> u16 {
    let bits = v.to_bits();
    if v.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    ((bits + round) >> 16) as u16
}

/// bf16 → f32 (exact).
pub fn bf16_to_f32(v: u16) -> f32 {
    f32::from_bits((v as u32) << 16)
}

impl PackedMatrix {
    /// Packs the row-major M × K matrix `a` (with a bias of M values, or none) in `precision`.
    /// `keep_plain` keeps an f32 copy for [`Backend::GemmCrate`].
    ///
    /// # Panics
    /// If `a.len() != m·k` or the bias is not M long: the layers check shapes before packing.
    pub fn pack(a: &[f32], m: usize, k: usize, bias: Option<&[f32]>, precision: Precision, keep_plain: bool) -> Self {
        assert_eq!(a.len(), m * k, "weight matrix of {m} x {k}");
        if let Some(b) = bias {
            assert_eq!(b.len(), m, "bias of {m}");
        }
        let panels = m.div_ceil(MR);
        let at = |p: usize, kk: usize, r: usize| {
            let row = p * MR + r;
            if row < m { a[row * k + kk] } else { 0.0 }
        };
        let store = match precision {
            Precision::F32 => {
                let mut v = Vec::with_capacity(panels * k * MR);
                for p in 0..panels {
                    for kk in 0..k {
                        for r in 0..MR {
                            v.push(at(p, kk, r));
                        }
                    }
                }
                Store::F32(v)
            }
            Precision::Bf16 => {
                let kp = k.div_ceil(2);
                let mut v = Vec::with_capacity(panels * kp * MR * 2);
                for p in 0..panels {
                    for q in 0..kp {
                        for r in 0..MR {
                            for kk in [2 * q, 2 * q + 1] {
                                v.push(if kk < k { f32_to_bf16(at(p, kk, r)) } else { 0 });
                            }
                        }
                    }
                }
                Store::Bf16(v)
            }
            Precision::Int8 => {
                let mut scale = vec![1.0f32; panels * MR];
                for (row, s) in scale.iter_mut().enumerate().take(m) {
                    let amax = a[row * k..(row + 1) * k].iter().fold(0.0f32, |acc, v| acc.max(v.abs()));
                    *s = if amax > 0.0 { amax / 127.0 } else { 1.0 };
                }
                let mut q = Vec::with_capacity(panels * k * MR);
                for p in 0..panels {
                    for kk in 0..k {
                        for r in 0..MR {
                            let s = scale[p * MR + r];
                            q.push((at(p, kk, r) / s).round().clamp(-127.0, 127.0) as i8);
                        }
                    }
                }
                Store::Int8 { q, scale }
            }
        };
        Self { m, k, store, plain: keep_plain.then(|| a.to_vec()), bias: bias.map(|b| b.to_vec()) }
    }

    /// Rows M.
    pub fn rows(&self) -> usize {
        self.m
    }

    /// Columns K (the inner dimension).
    pub fn cols(&self) -> usize {
        self.k
    }

    /// Bytes of stored weights (what a call streams).
    pub fn weight_bytes(&self) -> usize {
        match &self.store {
            Store::F32(v) => v.len() * 4,
            Store::Bf16(v) => v.len() * 2,
            Store::Int8 { q, scale } => q.len() + scale.len() * 4,
        }
    }

    /// The weights as the kernels see them (dequantized), row-major M × K: what the arithmetic
    /// uses, for error reports.
    pub fn dequantized(&self) -> Vec<f32> {
        let mut out = vec![0.0f32; self.m * self.k];
        for row in 0..self.m {
            let (p, r) = (row / MR, row % MR);
            for kk in 0..self.k {
                let i = (p * self.k + kk) * MR + r;
                out[row * self.k + kk] = match &self.store {
                    Store::F32(v) => v[i],
                    Store::Bf16(v) => bf16_to_f32(v[(p * self.k.div_ceil(2) + kk / 2) * MR * 2 + r * 2 + kk % 2]),
                    Store::Int8 { q, scale } => q[i] as f32 * scale[row],
                };
            }
        }
        out
    }

    /// out = A·X + bias, with X row-major K × N and out row-major M × N.
    ///
    /// # Panics
    /// If the slices do not have K·N and M·N values (the layers size them).
    pub fn matmul(&self, x: &[f32], n: usize, out: &mut [f32], exec: &Exec) {
        let (m, k) = (self.m, self.k);
        assert_eq!(x.len(), k * n, "activations of {k} x {n}");
        assert_eq!(out.len(), m * n, "output of {m} x {n}");
        if n == 0 || m == 0 {
            return;
        }
        if let (Backend::GemmCrate, Some(a)) = (exec.backend, &self.plain) {
            self.matmul_gemm_crate(a, x, n, out, exec);
            return;
        }
        if self.native_bf16(exec) {
            let pairs = bf16_pairs(k, n, |kk, j| x[kk * n + j]);
            return self.run_panels(XSource::Bf16Pairs(&pairs), n, out, exec);
        }
        // Several column blocks: X is repacked block by block ([block][k][NR], zero-padded), so
        // that the micro-kernel reads each k's NR values from one place instead of a strided row.
        match (n > NR).then(|| pack_columns(x, k, n)) {
            Some(packed) => self.run_panels(XSource::Blocks(&packed), n, out, exec),
            None => self.run_panels(XSource::Plain(x), n, out, exec),
        }
    }

    /// Whether this product multiplies in bf16 (bf16 weights on the `avx512+bf16` path).
    fn native_bf16(&self, exec: &Exec) -> bool {
        exec.path == KernelPath::Avx512Bf16 && matches!(self.store, Store::Bf16(_))
    }

    /// [`Self::matmul`] on X already in column blocks ([`COLUMN_BLOCK`] columns each, laid out
    /// `[block][k][COLUMN_BLOCK]`, zeros past N), as a convolution's unfolding writes it directly.
    pub fn matmul_packed_columns(&self, packed: &[f32], n: usize, out: &mut [f32], exec: &Exec) {
        let (m, k) = (self.m, self.k);
        assert_eq!(packed.len(), n.div_ceil(NR) * k * NR, "packed activations of {k} x {n}");
        assert_eq!(out.len(), m * n, "output of {m} x {n}");
        assert!(exec.backend == Backend::Native && n > NR, "packed columns are for the native kernels and more than one block");
        if self.native_bf16(exec) {
            let pairs = bf16_pairs(k, n, |kk, j| packed[((j / NR) * k + kk) * NR + j % NR]);
            return self.run_panels(XSource::Bf16Pairs(&pairs), n, out, exec);
        }
        self.run_panels(XSource::Blocks(packed), n, out, exec);
    }

    fn run_panels(&self, x: XSource<'_>, n: usize, out: &mut [f32], exec: &Exec) {
        let work = self.m * self.k * n;
        let run_panel = |p: usize, rows: &mut [f32]| self.panel(p, x, n, rows, exec.path);
        if exec.threads > 1 && work >= PARALLEL_MIN_WORK {
            exec.install(|| out.par_chunks_mut(MR * n).enumerate().for_each(|(p, rows)| run_panel(p, rows)));
        } else {
            for (p, rows) in out.chunks_mut(MR * n).enumerate() {
                run_panel(p, rows);
            }
        }
    }

    fn matmul_gemm_crate(&self, a: &[f32], x: &[f32], n: usize, out: &mut [f32], exec: &Exec) {
        let (m, k) = (self.m, self.k);
        let par = if exec.threads > 1 && m * k * n >= PARALLEL_MIN_WORK { gemm::Parallelism::Rayon(exec.threads) } else { gemm::Parallelism::None };
        // SAFETY: the pointers cover m×k, k×n and m×n row-major f32 matrices (checked above), with
        // column stride 1 and row strides k, n, n; dst is not read (read_dst = false).
        exec.install(|| unsafe {
            gemm::gemm(m, n, k, out.as_mut_ptr(), 1, n as isize, false, a.as_ptr(), 1, k as isize, x.as_ptr(), 1, n as isize, 0.0f32, 1.0f32, false, false, false, par);
        });
        if let Some(b) = &self.bias {
            for (row, bv) in out.chunks_mut(n).zip(b) {
                row.iter_mut().for_each(|v| *v += bv);
            }
        }
    }

    /// The rows of panel p: `rows` is (valid rows) × N of the output.
    ///
    /// With more columns than one block holds, k runs in slices of [`KC`] so that the panel's
    /// slice (KC·16 weights) stays in L1 while every column block uses it; the slices' sums are
    /// added into `rows`, and the scale and bias applied once at the end.
    fn panel(&self, p: usize, x: XSource<'_>, n: usize, rows: &mut [f32], path: KernelPath) {
        let k = self.k;
        let valid = rows.len() / n;
        let kc = if n > NR { KC } else { k.max(1) };
        rows.iter_mut().for_each(|v| *v = 0.0);
        let mut k0 = 0;
        while k0 < k {
            let kl = (k - k0).min(kc);
            let mut n0 = 0;
            while n0 < n {
                let nr = (n - n0).min(NR);
                let mut acc = [[0.0f32; MR]; NR];
                let start = self.store.offset(p, k, k0);
                // X's rows k0.. for these columns: in the packed block (stride NR) or in X itself.
                let (xs, ldx) = match x {
                    XSource::Blocks(pk) => (&pk[(n0 / NR) * k * NR + k0 * NR..], NR),
                    XSource::Plain(x) => (&x[k0 * n + n0..], n),
                    XSource::Bf16Pairs(pairs) => {
                        let from = ((n0 / NR) * k.div_ceil(2) + k0 / 2) * NR;
                        #[cfg(target_arch = "x86_64")]
                        if let Store::Bf16(v) = &self.store {
                            // SAFETY: pairs are built only on the avx512+bf16 path, which is taken
                            // only where AVX-512F and AVX-512 BF16 were detected (`Exec`); the
                            // panel holds ⌈kl/2⌉ pair-rows from `start`, the pairs ⌈kl/2⌉·NR values
                            // from `from`.
                            unsafe { avx512::dot_bf16(&v[start..], kl.div_ceil(2), &pairs[from..], nr, &mut acc) };
                        }
                        #[cfg(not(target_arch = "x86_64"))]
                        let _ = (pairs, from);
                        add_block(n, n0, nr, valid, rows, &acc);
                        n0 += nr;
                        continue;
                    }
                };
                match path {
                    #[cfg(target_arch = "x86_64")]
                    KernelPath::Avx512 | KernelPath::Avx512Bf16 => {
                        // SAFETY: these paths are taken only where AVX-512F was detected (`Exec`);
                        // the store holds the panel's kl k-rows from `start`, and X's kl rows from
                        // `xs` have ≥ nr values each.
                        unsafe { avx512::block(&self.store, start, kl, xs, ldx, nr, &mut acc) }
                    }
                    #[cfg(target_arch = "x86_64")]
                    KernelPath::Avx2Fma => {
                        // SAFETY: this path is taken only where AVX2 and FMA were detected
                        // (`Exec::new`, `Exec::with_path`); the store holds the panel's kl k-rows
                        // from `start`, and X's kl rows from `xs` have ≥ nr values each.
                        unsafe { avx2::block(&self.store, start, kl, xs, ldx, nr, &mut acc) }
                    }
                    _ => portable_block(&self.store, start, kl, xs, ldx, nr, &mut acc),
                }
                add_block(n, n0, nr, valid, rows, &acc);
                n0 += nr;
            }
            k0 += kl;
        }
        for r in 0..valid {
            let row = p * MR + r;
            let (scale, bias) = (self.row_scale(row), self.bias.as_ref().map_or(0.0, |b| b[row]));
            rows[r * n..(r + 1) * n].iter_mut().for_each(|v| *v = *v * scale + bias);
        }
    }

    fn row_scale(&self, row: usize) -> f32 {
        match &self.store {
            Store::Int8 { scale, .. } => scale[row],
            _ => 1.0,
        }
    }
}

/// rows[r][n0 + j] += acc[j][r] for a panel's valid rows.
#[inline]
fn add_block(n: usize, n0: usize, nr: usize, valid: usize, rows: &mut [f32], acc: &[[f32; MR]; NR]) {
    for r in 0..valid {
        for j in 0..nr {
            rows[r * n + n0 + j] += acc[j][r];
        }
    }
}

/// X (K × N, row-major) as column blocks of NR: block b holds, for each k, X[k][b·NR .. b·NR + NR]
/// (zeros past N).
fn pack_columns(x: &[f32], k: usize, n: usize) -> Vec<f32> {
    let blocks = n.div_ceil(NR);
    let mut out = vec![0.0f32; blocks * k * NR];
    for b in 0..blocks {
        let (n0, w) = (b * NR, (n - b * NR).min(NR));
        for kk in 0..k {
            out[(b * k + kk) * NR..(b * k + kk) * NR + w].copy_from_slice(&x[kk * n + n0..kk * n + n0 + w]);
        }
    }
    out
}

/// X (K × N, given by `x(k, j)`) as column blocks of NR bf16 pairs: block b holds, for each pair
/// q, the 32-bit values bf16(X[2q][j]) | bf16(X[2q + 1][j]) << 16 of its columns (zeros past K
/// and N): the activations of the `vdpbf16ps` kernel.
fn bf16_pairs(k: usize, n: usize, x: impl Fn(usize, usize) -> f32) -> Vec<u32> {
    let (blocks, kp) = (n.div_ceil(NR), k.div_ceil(2));
    let mut out = vec![0u32; blocks * kp * NR];
    for j in 0..n {
        let (b, c) = (j / NR, j % NR);
        for q in 0..kp {
            let lo = f32_to_bf16(x(2 * q, j)) as u32;
            let hi = if 2 * q + 1 < k { f32_to_bf16(x(2 * q + 1, j)) as u32 } else { 0 };
            out[(b * kp + q) * NR + c] = lo | (hi << 16);
        }
    }
    out
}

/// The micro-kernel in plain Rust: acc[j][r] = Σ_{kk < k} W[kk][r] · X[kk][j], with W the packed
/// values from element `base` of the store.
fn portable_block(store: &Store, base: usize, k: usize, x: &[f32], ldx: usize, nr: usize, acc: &mut [[f32; MR]; NR]) {
    for kk in 0..k {
        let mut w = [0.0f32; MR];
        match store {
            Store::F32(v) => w.copy_from_slice(&v[base + kk * MR..base + (kk + 1) * MR]),
            Store::Bf16(v) => {
                let pair = base + (kk / 2) * MR * 2 + kk % 2;
                w.iter_mut().enumerate().for_each(|(r, d)| *d = bf16_to_f32(v[pair + 2 * r]));
            }
            Store::Int8 { q, .. } => w.iter_mut().zip(&q[base + kk * MR..base + (kk + 1) * MR]).for_each(|(d, s)| *d = *s as f32),
        }
        let xr = &x[kk * ldx..kk * ldx + nr];
        for (j, &xv) in xr.iter().enumerate() {
            // A plain multiply-add: `mul_add` is a libm call where the target lacks FMA.
            for r in 0..MR {
                acc[j][r] += w[r] * xv;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Store, MR, NR};
    use std::arch::x86_64::*;

    /// One k at a time: `load(kk)` gives the 16 weights of k-row kk as two f32 vectors.
    #[inline(always)]
    unsafe fn kernel<const N: usize>(load: impl Fn(usize) -> (__m256, __m256), k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        let mut a0 = [_mm256_setzero_ps(); N];
        let mut a1 = [_mm256_setzero_ps(); N];
        for kk in 0..k {
            let (w0, w1) = load(kk);
            let xp = x.add(kk * ldx);
            for j in 0..N {
                let xb = _mm256_broadcast_ss(&*xp.add(j));
                a0[j] = _mm256_fmadd_ps(w0, xb, a0[j]);
                a1[j] = _mm256_fmadd_ps(w1, xb, a1[j]);
            }
        }
        for j in 0..N {
            _mm256_storeu_ps(acc[j].as_mut_ptr(), a0[j]);
            _mm256_storeu_ps(acc[j].as_mut_ptr().add(8), a1[j]);
        }
    }

    #[inline(always)]
    unsafe fn kernel_f32<const N: usize>(w: *const f32, k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        kernel::<N>(|kk| (_mm256_loadu_ps(w.add(kk * MR)), _mm256_loadu_ps(w.add(kk * MR + 8))), k, x, ldx, acc)
    }

    #[inline(always)]
    unsafe fn kernel_i8<const N: usize>(w: *const i8, k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        let load = |kk: usize| {
            let v = _mm_loadu_si128(w.add(kk * MR) as *const __m128i);
            (_mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(v)), _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_srli_si128(v, 8))))
        };
        kernel::<N>(load, k, x, ldx, acc)
    }

    /// bf16 pairs ([`Store::Bf16`]): per pair of k, rows 0–7 and 8–15 as two vectors of 32-bit
    /// lanes; W[r][2q] = lane << 16, W[r][2q + 1] = lane & 0xffff0000.
    #[inline(always)]
    unsafe fn kernel_bf16<const N: usize>(w: *const u16, k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        let high = _mm256_set1_epi32(0xffff_0000u32 as i32);
        let load = |kk: usize| {
            let lanes = w.add((kk / 2) * MR * 2) as *const __m256i;
            let (l0, l1) = (_mm256_loadu_si256(lanes), _mm256_loadu_si256(lanes.add(1)));
            if kk.is_multiple_of(2) {
                (_mm256_castsi256_ps(_mm256_slli_epi32(l0, 16)), _mm256_castsi256_ps(_mm256_slli_epi32(l1, 16)))
            } else {
                (_mm256_castsi256_ps(_mm256_and_si256(l0, high)), _mm256_castsi256_ps(_mm256_and_si256(l1, high)))
            }
        };
        kernel::<N>(load, k, x, ldx, acc)
    }

    macro_rules! by_width {
        ($nr:expr, $f:ident, $($arg:expr),*) => {
            match $nr {
                6 => $f::<6>($($arg),*),
                5 => $f::<5>($($arg),*),
                4 => $f::<4>($($arg),*),
                3 => $f::<3>($($arg),*),
                2 => $f::<2>($($arg),*),
                _ => $f::<1>($($arg),*),
            }
        };
    }
    pub(super) use by_width;

    /// acc[j][r] = Σ_{kk < k} W[kk][r] · X[kk][j] for j < nr, W the packed k-rows from element
    /// `base` of the store.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `store` holds the k packed k-rows from `base`; `x` has k rows of
    /// stride `ldx` with at least `nr` ≤ NR values each.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn block(store: &Store, base: usize, k: usize, x: &[f32], ldx: usize, nr: usize, acc: &mut [[f32; MR]; NR]) {
        let xp = x.as_ptr();
        match store {
            Store::F32(v) => by_width!(nr, kernel_f32, v.as_ptr().add(base), k, xp, ldx, acc),
            Store::Bf16(v) => by_width!(nr, kernel_bf16, v.as_ptr().add(base), k, xp, ldx, acc),
            Store::Int8 { q, .. } => by_width!(nr, kernel_i8, q.as_ptr().add(base), k, xp, ldx, acc),
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[allow(clippy::needless_range_loop)] // register arrays indexed in lockstep
mod avx512 {
    //! The AVX-512 micro-kernels: a panel's 16 rows in one 512-bit register, NR accumulators.
    use super::avx2::by_width;
    use super::{Store, MR, NR};
    use std::arch::x86_64::*;

    #[inline(always)]
    unsafe fn finish<const N: usize>(a: &[__m512; N], acc: &mut [[f32; MR]; NR]) {
        for j in 0..N {
            _mm512_storeu_ps(acc[j].as_mut_ptr(), a[j]);
        }
    }

    /// One k at a time: `load` gives the 16 weights of k-row kk as f32.
    #[inline(always)]
    unsafe fn kernel<const N: usize>(load: impl Fn(usize) -> __m512, k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        let mut a = [_mm512_setzero_ps(); N];
        for kk in 0..k {
            let w = load(kk);
            let xp = x.add(kk * ldx);
            for j in 0..N {
                a[j] = _mm512_fmadd_ps(w, _mm512_set1_ps(*xp.add(j)), a[j]);
            }
        }
        finish(&a, acc);
    }

    #[inline(always)]
    unsafe fn kernel_f32<const N: usize>(w: *const f32, k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        kernel::<N>(|kk| _mm512_loadu_ps(w.add(kk * MR)), k, x, ldx, acc)
    }

    #[inline(always)]
    unsafe fn kernel_i8<const N: usize>(w: *const i8, k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        kernel::<N>(|kk| _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(w.add(kk * MR) as *const __m128i))), k, x, ldx, acc)
    }

    /// bf16 pairs widened: W[r][2q] = lane << 16, W[r][2q + 1] = lane & 0xffff0000.
    #[inline(always)]
    unsafe fn kernel_bf16<const N: usize>(w: *const u16, k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        let high = _mm512_set1_epi32(0xffff_0000u32 as i32);
        kernel::<N>(
            |kk| {
                let lanes = _mm512_loadu_si512(w.add((kk / 2) * MR * 2) as *const __m512i);
                _mm512_castsi512_ps(if kk.is_multiple_of(2) { _mm512_slli_epi32(lanes, 16) } else { _mm512_and_si512(lanes, high) })
            },
            k,
            x,
            ldx,
            acc,
        )
    }

    /// acc[j][r] = Σ_{kk < k} W[kk][r] · X[kk][j] for j < nr (weights widened to f32).
    ///
    /// # Safety
    /// The CPU has AVX-512F; `store` holds the k packed k-rows from `base`; `x` has k rows of
    /// stride `ldx` with at least `nr` ≤ NR values each.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block(store: &Store, base: usize, k: usize, x: &[f32], ldx: usize, nr: usize, acc: &mut [[f32; MR]; NR]) {
        let xp = x.as_ptr();
        match store {
            Store::F32(v) => by_width!(nr, kernel_f32, v.as_ptr().add(base), k, xp, ldx, acc),
            Store::Bf16(v) => by_width!(nr, kernel_bf16, v.as_ptr().add(base), k, xp, ldx, acc),
            Store::Int8 { q, .. } => by_width!(nr, kernel_i8, q.as_ptr().add(base), k, xp, ldx, acc),
        }
    }

    #[inline(always)]
    unsafe fn kernel_dot<const N: usize>(w: *const u16, pairs: usize, x: *const u32, acc: &mut [[f32; MR]; NR]) {
        let mut a = [_mm512_setzero_ps(); N];
        for q in 0..pairs {
            // 16 rows × 2 k of bf16 against each column's broadcast pair of bf16 activations.
            let wv: __m512bh = std::mem::transmute(_mm512_loadu_si512(w.add(q * MR * 2) as *const __m512i));
            let xp = x.add(q * NR);
            for j in 0..N {
                let xv: __m512bh = std::mem::transmute(_mm512_set1_epi32(*xp.add(j) as i32));
                a[j] = _mm512_dpbf16_ps(a[j], wv, xv);
            }
        }
        finish(&a, acc);
    }

    /// acc[j][r] = Σ_q W[q][r]·X[q][j] over pairs of k with bf16 products (`vdpbf16ps`), W the
    /// store's bf16 pairs from the slice's start, X the activations' bf16 pairs (stride NR).
    ///
    /// # Safety
    /// The CPU has AVX-512F and AVX-512 BF16; `w` holds `pairs`·MR·2 values, `x` `pairs`·NR.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn dot_bf16(w: &[u16], pairs: usize, x: &[u32], nr: usize, acc: &mut [[f32; MR]; NR]) {
        debug_assert!(w.len() >= pairs * MR * 2 && x.len() >= pairs * NR);
        by_width!(nr, kernel_dot, w.as_ptr(), pairs, x.as_ptr(), acc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn naive(a: &[f32], x: &[f32], bias: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let s: f64 = (0..k).map(|kk| a[i * k + kk] as f64 * x[kk * n + j] as f64).sum();
                out[i * n + j] = (s + bias[i] as f64) as f32;
            }
        }
        out
    }

    fn max_rel(got: &[f32], want: &[f32]) -> f32 {
        let scale = want.iter().fold(0.0f32, |a, v| a.max(v.abs()));
        got.iter().zip(want).fold(0.0f32, |a, (g, w)| a.max((g - w).abs())) / scale
    }

    #[test]
    fn every_path_backend_and_precision_computes_the_product() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        // Shapes with panel and column tails, single- and multi-threaded sizes.
        for &(m, k, n) in &[(1, 1, 1), (17, 5, 7), (40, 33, 13), (256, 640, 16), (64, 256, 4), (48, 517, 9)] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let x: Vec<f32> = (0..k * n).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let bias: Vec<f32> = (0..m).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let want = naive(&a, &x, &bias, m, k, n);
            // The activations as the bf16 dot products see them.
            let xr: Vec<f32> = x.iter().map(|v| bf16_to_f32(f32_to_bf16(*v))).collect();
            for threads in [1, 2] {
                for path in crate::cpu::CpuFeatures::detect().paths() {
                    let exec = Exec::new(threads, Backend::Native).with_path(path);
                    assert_eq!(exec.path, path);
                    for (prec, tol) in [(Precision::F32, 1e-5), (Precision::Bf16, 1e-2), (Precision::Int8, 2e-2)] {
                        let packed = PackedMatrix::pack(&a, m, k, Some(&bias), prec, false);
                        let mut out = vec![f32::NAN; m * n];
                        packed.matmul(&x, n, &mut out, &exec);
                        let e = max_rel(&out, &want);
                        assert!(e < tol, "{m}x{k}x{n} {prec:?} {path:?} threads {threads}: rel error {e}");
                        // Against the dequantized weights (and, multiplying in bf16, the rounded
                        // activations) the only error is the f32 sums'.
                        let native_bf16 = prec == Precision::Bf16 && path == KernelPath::Avx512Bf16;
                        let deq = naive(&packed.dequantized(), if native_bf16 { &xr } else { &x }, &bias, m, k, n);
                        assert!(max_rel(&out, &deq) < 1e-5, "{m}x{k}x{n} {prec:?} {path:?} against its own weights");
                        // The column-block entry point (as a convolution's unfolding calls it).
                        if n > NR {
                            let mut out2 = vec![f32::NAN; m * n];
                            packed.matmul_packed_columns(&pack_columns(&x, k, n), n, &mut out2, &exec);
                            assert_eq!(out, out2, "{m}x{k}x{n} {prec:?} {path:?}: packed columns");
                        }
                    }
                }
                let exec = Exec::new(threads, Backend::GemmCrate);
                let packed = PackedMatrix::pack(&a, m, k, Some(&bias), Precision::F32, true);
                let mut out = vec![f32::NAN; m * n];
                packed.matmul(&x, n, &mut out, &exec);
                assert!(max_rel(&out, &want) < 1e-5, "gemm crate {m}x{k}x{n}");
            }
        }
    }

    #[test]
    fn bf16_rounds_to_nearest_even() {
        assert_eq!(f32_to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is exactly half-way between two bf16 values: it rounds to the even one (1.0).
        assert_eq!(f32_to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(f32_to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert!(bf16_to_f32(f32_to_bf16(f32::NAN)).is_nan());
        assert_eq!(bf16_to_f32(f32_to_bf16(-2.5)), -2.5);
    }
}
