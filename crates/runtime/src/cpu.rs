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
            KernelPath::Avx2Fma => "avx2+fma",
            KernelPath::Portable => "portable",
        }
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

    /// The fastest kernel path this CPU supports.
    pub fn best_path(&self) -> KernelPath {
        if self.avx2 && self.fma {
            KernelPath::Avx2Fma
        } else {
            KernelPath::Portable
        }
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
