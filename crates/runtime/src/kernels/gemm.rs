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
//! The sums run over k in order, in f32 with fused multiply-adds (libtorch's f32 kernels block
//! and reorder theirs), so the results agree with libtorch to rounding, about 1e-6 relative.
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

    /// The same executor forced onto `path` (tests compare the paths).
    pub fn with_path(mut self, path: KernelPath) -> Self {
        if path == KernelPath::Avx2Fma && crate::cpu::CpuFeatures::detect().best_path() != KernelPath::Avx2Fma {
            return self;
        }
        self.path = path;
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

#[derive(Debug, Clone)]
enum Store {
    F32(Vec<f32>),
    Bf16(Vec<u16>),
    Int8 { q: Vec<i8>, scale: Vec<f32> },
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
                let mut v = Vec::with_capacity(panels * k * MR);
                for p in 0..panels {
                    for kk in 0..k {
                        for r in 0..MR {
                            v.push(f32_to_bf16(at(p, kk, r)));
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
                    Store::Bf16(v) => bf16_to_f32(v[i]),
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
        // Several column blocks: X is repacked block by block ([block][k][NR], zero-padded), so
        // that the micro-kernel reads each k's NR values from one place instead of a strided row.
        let packed = (n > NR).then(|| pack_columns(x, k, n));
        self.run_panels(x, packed.as_deref(), n, out, exec);
    }

    /// [`Self::matmul`] on X already in column blocks ([`COLUMN_BLOCK`] columns each, laid out
    /// `[block][k][COLUMN_BLOCK]`, zeros past N), as a convolution's unfolding writes it directly.
    pub fn matmul_packed_columns(&self, packed: &[f32], n: usize, out: &mut [f32], exec: &Exec) {
        let (m, k) = (self.m, self.k);
        assert_eq!(packed.len(), n.div_ceil(NR) * k * NR, "packed activations of {k} x {n}");
        assert_eq!(out.len(), m * n, "output of {m} x {n}");
        assert!(exec.backend == Backend::Native && n > NR, "packed columns are for the native kernels and more than one block");
        self.run_panels(&[], Some(packed), n, out, exec);
    }

    fn run_panels(&self, x: &[f32], packed: Option<&[f32]>, n: usize, out: &mut [f32], exec: &Exec) {
        let work = self.m * self.k * n;
        let run_panel = |p: usize, rows: &mut [f32]| self.panel(p, x, packed, n, rows, exec.path);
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
    fn panel(&self, p: usize, x: &[f32], packed: Option<&[f32]>, n: usize, rows: &mut [f32], path: KernelPath) {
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
                // X's rows k0.. for these columns: in the packed block (stride NR) or in X itself.
                let (xs, ldx) = match packed {
                    Some(pk) => (&pk[(n0 / NR) * k * NR + k0 * NR..], NR),
                    None => (&x[k0 * n + n0..], n),
                };
                match path {
                    #[cfg(target_arch = "x86_64")]
                    KernelPath::Avx2Fma => {
                        // SAFETY: this path is chosen only where AVX2 and FMA were detected
                        // (`Exec::new`, `Exec::with_path`); the panel holds k·MR values from p·k·MR
                        // on (k0 + kl ≤ k), and X's rows k0.. have n ≥ n0 + nr values.
                        unsafe { avx2::block(&self.store, p * k + k0, kl, xs, ldx, nr, &mut acc) }
                    }
                    _ => portable_block(&self.store, p * k + k0, kl, xs, ldx, nr, &mut acc),
                }
                for r in 0..valid {
                    for j in 0..nr {
                        rows[r * n + n0 + j] += acc[j][r];
                    }
                }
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

/// The micro-kernel in plain Rust: acc[j][r] = Σ_{kk < k} W[start + kk][r] · X[kk][j], with
/// W the packed values (`start` counts k-rows of 16 values from the store's beginning).
fn portable_block(store: &Store, start: usize, k: usize, x: &[f32], ldx: usize, nr: usize, acc: &mut [[f32; MR]; NR]) {
    let base = start * MR;
    for kk in 0..k {
        let mut w = [0.0f32; MR];
        match store {
            Store::F32(v) => w.copy_from_slice(&v[base + kk * MR..base + (kk + 1) * MR]),
            Store::Bf16(v) => w.iter_mut().zip(&v[base + kk * MR..base + (kk + 1) * MR]).for_each(|(d, s)| *d = bf16_to_f32(*s)),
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

    /// Loads the 16 weights of one k as two f32 vectors.
    trait Load {
        type Elem;
        unsafe fn load(ptr: *const Self::Elem) -> (__m256, __m256);
    }
    struct F32;
    struct Bf16;
    struct I8;
    impl Load for F32 {
        type Elem = f32;
        #[inline(always)]
        unsafe fn load(ptr: *const f32) -> (__m256, __m256) {
            (_mm256_loadu_ps(ptr), _mm256_loadu_ps(ptr.add(8)))
        }
    }
    impl Load for Bf16 {
        type Elem = u16;
        #[inline(always)]
        unsafe fn load(ptr: *const u16) -> (__m256, __m256) {
            // 16 bf16 → 2 × 8 f32: zero-extend to 32 bits, shift into the high half.
            let lo = _mm256_cvtepu16_epi32(_mm_loadu_si128(ptr as *const __m128i));
            let hi = _mm256_cvtepu16_epi32(_mm_loadu_si128(ptr.add(8) as *const __m128i));
            (_mm256_castsi256_ps(_mm256_slli_epi32(lo, 16)), _mm256_castsi256_ps(_mm256_slli_epi32(hi, 16)))
        }
    }
    impl Load for I8 {
        type Elem = i8;
        #[inline(always)]
        unsafe fn load(ptr: *const i8) -> (__m256, __m256) {
            let v = _mm_loadu_si128(ptr as *const __m128i);
            let lo = _mm256_cvtepi8_epi32(v);
            let hi = _mm256_cvtepi8_epi32(_mm_srli_si128(v, 8));
            (_mm256_cvtepi32_ps(lo), _mm256_cvtepi32_ps(hi))
        }
    }

    #[inline(always)]
    unsafe fn kernel<L: Load, const N: usize>(w: *const L::Elem, k: usize, x: *const f32, ldx: usize, acc: &mut [[f32; MR]; NR]) {
        let mut a0 = [_mm256_setzero_ps(); N];
        let mut a1 = [_mm256_setzero_ps(); N];
        for kk in 0..k {
            let (w0, w1) = L::load(w.add(kk * MR));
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

    #[target_feature(enable = "avx2,fma")]
    unsafe fn typed<L: Load>(w: *const L::Elem, k: usize, x: *const f32, ldx: usize, nr: usize, acc: &mut [[f32; MR]; NR]) {
        match nr {
            6 => kernel::<L, 6>(w, k, x, ldx, acc),
            5 => kernel::<L, 5>(w, k, x, ldx, acc),
            4 => kernel::<L, 4>(w, k, x, ldx, acc),
            3 => kernel::<L, 3>(w, k, x, ldx, acc),
            2 => kernel::<L, 2>(w, k, x, ldx, acc),
            _ => kernel::<L, 1>(w, k, x, ldx, acc),
        }
    }

    /// acc[j][r] = Σ_{kk < k} W[start + kk][r] · X[kk][j] for j < nr, W the packed k-rows of 16.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `store` holds (start + k)·MR values; `x` has k rows of stride
    /// `ldx` with at least `nr` ≤ NR values each.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn block(store: &Store, start: usize, k: usize, x: &[f32], ldx: usize, nr: usize, acc: &mut [[f32; MR]; NR]) {
        let base = start * MR;
        let xp = x.as_ptr();
        match store {
            Store::F32(v) => typed::<F32>(v.as_ptr().add(base), k, xp, ldx, nr, acc),
            Store::Bf16(v) => typed::<Bf16>(v.as_ptr().add(base), k, xp, ldx, nr, acc),
            Store::Int8 { q, .. } => typed::<I8>(q.as_ptr().add(base), k, xp, ldx, nr, acc),
        }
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
        for &(m, k, n) in &[(1, 1, 1), (17, 5, 7), (40, 33, 13), (256, 640, 16), (64, 256, 4)] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let x: Vec<f32> = (0..k * n).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let bias: Vec<f32> = (0..m).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let want = naive(&a, &x, &bias, m, k, n);
            for threads in [1, 2] {
                for path in [KernelPath::Portable, KernelPath::Avx2Fma] {
                    let exec = Exec::new(threads, Backend::Native).with_path(path);
                    for (prec, tol) in [(Precision::F32, 1e-5), (Precision::Bf16, 1e-2), (Precision::Int8, 2e-2)] {
                        let packed = PackedMatrix::pack(&a, m, k, Some(&bias), prec, false);
                        let mut out = vec![f32::NAN; m * n];
                        packed.matmul(&x, n, &mut out, &exec);
                        let e = max_rel(&out, &want);
                        assert!(e < tol, "{m}x{k}x{n} {prec:?} {path:?} threads {threads}: rel error {e}");
                        // Against the dequantized weights the only error is the f32 sums'.
                        let deq = naive(&packed.dequantized(), &x, &bias, m, k, n);
                        assert!(max_rel(&out, &deq) < 1e-5, "{m}x{k}x{n} {prec:?} {path:?} against its own weights");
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
