//! Bit-exact ports of the numpy random machinery the references use: gym-pusht's reset
//! (`Generator`), diffusion_policy's legacy reset (`RandomState`) and its train/val episode split
//! (`Generator.choice(replace=False)`).
//!
//! * [`SeedSequence`] (numpy `bit_generator.pyx`): entropy → 4-word pool via `hashmix`/`mix`
//!   (constants INIT_A, MULT_A, MIX_MULT_L/R), then `generate_state` with INIT_B/MULT_B.
//! * [`Pcg64`] (numpy `pcg64.h`): 128-bit LCG `s ← s·M + inc` with XSL-RR output, seeded
//!   `pcg64_srandom_r(state = w0<<64|w1, seq = w2<<64|w3)` from `generate_state(4, uint64)`;
//!   `next_uint32` buffers the high half of a 64-bit draw (`has_uint32`).
//! * [`Generator`]: `integers(lo, hi)` for int64 ranges below 2³² (Lemire's multiply-and-reject
//!   on 32-bit draws, `buffered_bounded_lemire_uint32`) and `uniform(lo, hi) = lo + (hi−lo)·u`,
//!   `u = (next_uint64 >> 11)·2⁻⁵³`.
//! * [`RandomState`] (legacy, `mt19937.c` + `legacy-distributions.c`): MT19937 `init_genrand`,
//!   `randint` by masked rejection, `random_sample` as `(a·2²⁶ + b)/2⁵³` from two 32-bit words,
//!   `randn` by the polar Box–Muller method with the cached second value.

const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;
const POOL_SIZE: usize = 4;

/// numpy's `SeedSequence` for an integer entropy and no spawn key.
#[derive(Clone, Debug)]
pub struct SeedSequence {
    pool: [u32; POOL_SIZE],
}

fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut value = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    value = value.wrapping_mul(*hash_const);
    value ^ (value >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L.wrapping_mul(x).wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

impl SeedSequence {
    /// `SeedSequence(entropy)` for a non-negative integer.
    pub fn new(entropy: u64) -> SeedSequence {
        // _int_to_uint32_array: little-endian 32-bit words, [0] for 0.
        let mut words: Vec<u32> = Vec::new();
        let mut n = entropy;
        if n == 0 {
            words.push(0);
        }
        while n > 0 {
            words.push((n & 0xFFFF_FFFF) as u32);
            n >>= 32;
        }
        let mut pool = [0u32; POOL_SIZE];
        let mut hash_const = INIT_A;
        for (i, p) in pool.iter_mut().enumerate() {
            *p = hashmix(words.get(i).copied().unwrap_or(0), &mut hash_const);
        }
        for i_src in 0..POOL_SIZE {
            for i_dst in 0..POOL_SIZE {
                if i_src != i_dst {
                    let h = hashmix(pool[i_src], &mut hash_const);
                    pool[i_dst] = mix(pool[i_dst], h);
                }
            }
        }
        for &w in words.iter().skip(POOL_SIZE) {
            for p in pool.iter_mut() {
                let h = hashmix(w, &mut hash_const);
                *p = mix(*p, h);
            }
        }
        SeedSequence { pool }
    }

    /// `generate_state(n_words, uint32)`.
    pub fn generate_state_u32(&self, n_words: usize) -> Vec<u32> {
        let mut hash_const = INIT_B;
        (0..n_words)
            .map(|i| {
                let mut d = self.pool[i % POOL_SIZE] ^ hash_const;
                hash_const = hash_const.wrapping_mul(MULT_B);
                d = d.wrapping_mul(hash_const);
                d ^ (d >> XSHIFT)
            })
            .collect()
    }

    /// `generate_state(n_words, uint64)`: pairs of 32-bit words, low word first.
    pub fn generate_state_u64(&self, n_words: usize) -> Vec<u64> {
        let w = self.generate_state_u32(2 * n_words);
        (0..n_words).map(|i| (w[2 * i] as u64) | ((w[2 * i + 1] as u64) << 32)).collect()
    }
}

const PCG_MULT: u128 = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645;

/// numpy's `PCG64` bit generator.
#[derive(Clone, Debug)]
pub struct Pcg64 {
    state: u128,
    inc: u128,
    has_uint32: bool,
    uinteger: u32,
}

impl Pcg64 {
    /// `PCG64(SeedSequence(seed))`.
    pub fn from_seed(seed: u64) -> Pcg64 {
        let w = SeedSequence::new(seed).generate_state_u64(4);
        let initstate = ((w[0] as u128) << 64) | w[1] as u128;
        let initseq = ((w[2] as u128) << 64) | w[3] as u128;
        let mut g = Pcg64 { state: 0, inc: (initseq << 1) | 1, has_uint32: false, uinteger: 0 };
        g.step();
        g.state = g.state.wrapping_add(initstate);
        g.step();
        g
    }

    #[inline]
    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// `next_uint64`.
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let s = self.state;
        let x = ((s >> 64) as u64) ^ (s as u64);
        x.rotate_right((s >> 122) as u32)
    }

    /// `next_uint32` (buffers the high half).
    pub fn next_u32(&mut self) -> u32 {
        if self.has_uint32 {
            self.has_uint32 = false;
            return self.uinteger;
        }
        let n = self.next_u64();
        self.has_uint32 = true;
        self.uinteger = (n >> 32) as u32;
        (n & 0xFFFF_FFFF) as u32
    }

    /// `next_double`: 53 random bits in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }
}

/// numpy's `Generator` (only what Push-T needs), over PCG64 — `np.random.default_rng(seed)`,
/// which is also gymnasium's `np_random(seed)`.
#[derive(Clone, Debug)]
pub struct Generator {
    bitgen: Pcg64,
}

impl Generator {
    /// `np.random.default_rng(seed)`.
    pub fn new(seed: u64) -> Generator {
        Generator { bitgen: Pcg64::from_seed(seed) }
    }

    /// `integers(low, high)` (int64, high exclusive, `low < high`).
    pub fn integers(&mut self, low: i64, high: i64) -> i64 {
        low + self.bounded((high - low - 1) as u64) as i64
    }

    /// A uniform integer in `[0, max]`: numpy's `random_bounded_uint64` with Lemire's
    /// multiply-and-reject, on buffered 32-bit draws when `max < 2³²`, else on 64-bit draws.
    pub fn bounded(&mut self, max: u64) -> u64 {
        if max == 0 {
            return 0;
        }
        if max <= u32::MAX as u64 {
            if max == u32::MAX as u64 {
                return self.bitgen.next_u32() as u64;
            }
            let excl = max + 1;
            let mut m = self.bitgen.next_u32() as u64 * excl;
            let mut left = m & 0xFFFF_FFFF;
            if left < excl {
                let threshold = (u32::MAX as u64 - max) % excl;
                while left < threshold {
                    m = self.bitgen.next_u32() as u64 * excl;
                    left = m & 0xFFFF_FFFF;
                }
            }
            return m >> 32;
        }
        if max == u64::MAX {
            return self.bitgen.next_u64();
        }
        let excl = max + 1;
        let mut m = self.bitgen.next_u64() as u128 * excl as u128;
        let mut left = m as u64;
        if left < excl {
            let threshold = (u64::MAX - max) % excl;
            while left < threshold {
                m = self.bitgen.next_u64() as u128 * excl as u128;
                left = m as u64;
            }
        }
        (m >> 64) as u64
    }

    /// The raw 64-bit output of the bit generator (`random_raw`).
    pub fn next_u64(&mut self) -> u64 {
        self.bitgen.next_u64()
    }

    /// The *set* that `choice(pop, size, replace=False)` draws, sorted ascending (numpy's final
    /// shuffle of the order is skipped). `size` is capped at `pop`.
    pub fn choice_without_replacement(&mut self, pop: usize, size: usize) -> Vec<usize> {
        let size = size.min(pop);
        let mut out: Vec<usize> = if pop > 10_000 && size > pop / 50 {
            // numpy's tail shuffle of 0..pop.
            let mut idx: Vec<usize> = (0..pop).collect();
            for i in (pop.saturating_sub(size).max(1)..pop).rev() {
                let j = self.bounded(i as u64) as usize;
                idx.swap(i, j);
            }
            idx[pop - size..].to_vec()
        } else {
            // Floyd's algorithm, as numpy.
            let mut seen = std::collections::HashSet::with_capacity(size);
            let mut res = Vec::with_capacity(size);
            for j in pop - size..pop {
                let val = self.bounded(j as u64) as usize;
                let pick = if seen.contains(&val) { j } else { val };
                seen.insert(pick);
                res.push(pick);
            }
            res
        };
        out.sort_unstable();
        out
    }

    /// `uniform(low, high)`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        let range = high - low;
        low + range * self.bitgen.next_f64()
    }

    /// `random()`.
    pub fn random(&mut self) -> f64 {
        self.bitgen.next_f64()
    }
}

const MT_N: usize = 624;
const MT_M: usize = 397;

/// numpy's legacy `RandomState` over MT19937.
#[derive(Clone, Debug)]
pub struct RandomState {
    key: [u32; MT_N],
    pos: usize,
    gauss: Option<f64>,
}

impl RandomState {
    /// `RandomState(seed)` for `0 ≤ seed < 2³²` (`mt19937_seed`, Knuth's init_genrand).
    pub fn new(seed: u32) -> RandomState {
        let mut key = [0u32; MT_N];
        let mut s = seed;
        for (pos, k) in key.iter_mut().enumerate() {
            *k = s;
            s = 1_812_433_253u32.wrapping_mul(s ^ (s >> 30)).wrapping_add(pos as u32 + 1);
        }
        RandomState { key, pos: MT_N, gauss: None }
    }

    fn generate(&mut self) {
        const UPPER: u32 = 0x8000_0000;
        const LOWER: u32 = 0x7fff_ffff;
        const MATRIX_A: u32 = 0x9908_b0df;
        let k = &mut self.key;
        for i in 0..MT_N {
            let y = (k[i] & UPPER) | (k[(i + 1) % MT_N] & LOWER);
            let mut x = k[(i + MT_M) % MT_N] ^ (y >> 1);
            if y & 1 != 0 {
                x ^= MATRIX_A;
            }
            k[i] = x;
        }
        self.pos = 0;
    }

    /// `genrand_int32`.
    pub fn next_u32(&mut self) -> u32 {
        if self.pos >= MT_N {
            self.generate();
        }
        let mut y = self.key[self.pos];
        self.pos += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }

    /// `random_sample()` (`legacy_double`).
    pub fn random_sample(&mut self) -> f64 {
        let a = (self.next_u32() >> 5) as f64;
        let b = (self.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// `randint(low, high)` (high exclusive), masked rejection sampling.
    pub fn randint(&mut self, low: i64, high: i64) -> i64 {
        let rng = (high - low - 1) as u64;
        if rng == 0 {
            return low;
        }
        let mut mask = rng;
        for s in [1, 2, 4, 8, 16, 32] {
            mask |= mask >> s;
        }
        if rng <= 0xFFFF_FFFF {
            let mask32 = mask as u32;
            loop {
                let val = self.next_u32() & mask32;
                if val as u64 <= rng {
                    return low + val as i64;
                }
            }
        }
        loop {
            let val = (((self.next_u32() as u64) << 32) | self.next_u32() as u64) & mask;
            if val <= rng {
                return low + val as i64;
            }
        }
    }

    /// `randn()` (`legacy_gauss`, polar Box–Muller with the cached second value).
    pub fn randn(&mut self) -> f64 {
        if let Some(g) = self.gauss.take() {
            return g;
        }
        loop {
            let x1 = 2.0 * self.random_sample() - 1.0;
            let x2 = 2.0 * self.random_sample() - 1.0;
            let r2 = x1 * x1 + x2 * x2;
            if r2 >= 1.0 || r2 == 0.0 {
                continue;
            }
            let f = (-2.0 * r2.ln() / r2).sqrt();
            self.gauss = Some(f * x1);
            return f * x2;
        }
    }
}
