//! What this CPU can do, detected at run time, and which kernel path the runtime takes on it.
//!
//! The development machines change from one day to the next (an Intel Xeon with AVX-512, BF16
//! and AMX one day, an AMD EPYC with AVX2 only the next), so nothing is chosen at compile time:
//! the kernels ask [`CpuFeatures::detect`] once and every benchmark prints [`CpuFeatures::describe`]
//! beside its figures.

/// The instruction sets the kernels care about, and the CPU's model name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CpuFeatures {
    /// `model name` of /proc/cpuinfo (or the architecture where there is none).
    pub model: String,
    pub avx2: bool,
    pub fma: bool,
    pub avx512f: bool,
    /// AVX-512 BF16 (`vdpbf16ps`).
    pub avx512bf16: bool,
    /// AVX-512 VNNI (`vpdpbusd`).
    pub avx512vnni: bool,
    /// AMX tiles for bf16.
    pub amx_bf16: bool,
}

/// The kernel path the matrix products take on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelPath {
    /// [`KernelPath::Avx512`], and bf16 weights multiplied natively: the activations rounded to
    /// bf16 and each pair of k summed by `vdpbf16ps` (AVX-512 BF16), as bf16 hardware does.
    Avx512Bf16,
    /// 512-bit FMA micro-kernels (AVX-512F): one register holds a panel's 16 rows; bf16 and int8
    /// weights are widened to f32 in registers.
    Avx512,
    /// 256-bit FMA micro-kernels (x86-64 with AVX2 and FMA); bf16 and int8 weights are widened
    /// to f32 in registers.
    Avx2Fma,
    /// Portable Rust loops (any other CPU), the compiler's own vectorization.
    Portable,
}

impl KernelPath {
    /// The path's name, as printed beside figures.
    pub fn name(self) -> &'static str {
        match self {
            KernelPath::Avx512Bf16 => "avx512+bf16",
            KernelPath::Avx512 => "avx512",
            KernelPath::Avx2Fma => "avx2+fma",
            KernelPath::Portable => "portable",
        }
    }

    /// Every path, fastest first.
    pub const ALL: [KernelPath; 4] = [KernelPath::Avx512Bf16, KernelPath::Avx512, KernelPath::Avx2Fma, KernelPath::Portable];

    /// Parses a path's [`name`](Self::name).
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == s)
    }
}

impl CpuFeatures {
    /// Detects the features of the CPU this process runs on.
    pub fn detect() -> Self {
        let model = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string()))
            .unwrap_or_else(|| std::env::consts::ARCH.to_string());
        #[cfg(target_arch = "x86_64")]
        {
            Self {
                model,
                avx2: std::arch::is_x86_feature_detected!("avx2"),
                fma: std::arch::is_x86_feature_detected!("fma"),
                avx512f: std::arch::is_x86_feature_detected!("avx512f"),
                avx512bf16: std::arch::is_x86_feature_detected!("avx512bf16"),
                avx512vnni: std::arch::is_x86_feature_detected!("avx512vnni"),
                // std's detection of AMX is unstable: read the kernel's flag instead.
                amx_bf16: std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|s| s.lines().any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "amx_bf16"))),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Self { model, avx2: false, fma: false, avx512f: false, avx512bf16: false, avx512vnni: false, amx_bf16: false }
        }
    }

    /// Whether this CPU can take `path`.
    pub fn supports(&self, path: KernelPath) -> bool {
        match path {
            KernelPath::Avx512Bf16 => self.avx512f && self.avx512bf16,
            KernelPath::Avx512 => self.avx512f,
            KernelPath::Avx2Fma => self.avx2 && self.fma,
            KernelPath::Portable => true,
        }
    }

    /// The paths this CPU can take, fastest first.
    pub fn paths(&self) -> Vec<KernelPath> {
        KernelPath::ALL.into_iter().filter(|p| self.supports(*p)).collect()
    }

    /// The fastest kernel path this CPU supports (the environment variable
    /// `DIFFPOLICY_KERNEL_PATH`, a path's name, picks a slower one for comparisons).
    pub fn best_path(&self) -> KernelPath {
        if let Some(p) = std::env::var("DIFFPOLICY_KERNEL_PATH").ok().as_deref().and_then(KernelPath::parse) {
            if self.supports(p) {
                return p;
            }
        }
        self.paths()[0]
    }

    /// One line for reports: the model, the features present, the path taken.
    pub fn describe(&self) -> String {
        let flags: Vec<&str> = [
            ("avx2", self.avx2),
            ("fma", self.fma),
            ("avx512f", self.avx512f),
            ("avx512bf16", self.avx512bf16),
            ("avx512vnni", self.avx512vnni),
            ("amx-bf16", self.amx_bf16),
        ]
        .iter()
        .filter(|(_, on)| *on)
        .map(|(n, _)| *n)
        .collect();
        format!("{} [{}], kernel path {}", self.model, flags.join(" "), self.best_path().name())
    }
}
