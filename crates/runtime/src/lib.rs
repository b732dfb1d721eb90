//! diffpolicy's inference runtime without libtorch.
//!
//! It loads the checkpoints that training writes (one safetensors file with the run config in its
//! metadata) and runs the inference path of the diffusion policies: the normalizer, the
//! `ConditionalUnet1D` with FiLM or the `TransformerForDiffusion`, the ResNet-18 image encoder or
//! DP3's point-cloud encoder, the DDPM / DDIM samplers with diffusers' numerics and the
//! Consistency Policy student's 1–3 jumps, on
//! hand-written CPU kernels with f32, bf16 or int8 weights ([`kernels::gemm`]). What it cannot
//! run (another kind, another network, a layer it does not implement) it refuses by name.
//!
//! The crate depends on no tensor library: a robot's computer needs this crate's binary, not a
//! 2 GB libtorch. Training, and the policies it does not run, stay on `diffpolicy-nn` (tch); the
//! parity tests in `diffpolicy`'s test suite compare the two on the same checkpoints.
//!
//! | module | what |
//! |---|---|
//! | [`checkpoint`] | a training checkpoint read and validated (settings and tensors) |
//! | [`cpu`] | instruction sets detected at run time, the kernel path taken |
//! | [`kernels`] | the packed matrix product (f32 / bf16 / int8 weights; AVX-512 BF16, AVX-512, AVX2+FMA or portable) |
//! | [`tensor`] | `Seq`, the (C, B, T) activations |
//! | [`weights`] | named tensors from safetensors, each taken once and shape-checked |
//! | [`layers`] | Conv1d, ConvTranspose1d, Linear, GroupNorm, LayerNorm (+ Mish or ReLU), GELU, the step embedding |
//! | [`unet1d`] | `ConditionalUnet1D` |
//! | [`transformer`] | `TransformerForDiffusion` (DP-T): pre-norm encoder/decoder layers, masked attention |
//! | [`point_cloud`] | DP3's PointNet + state MLP over point-cloud observations |
//! | [`conv2d`] | Conv2d, MaxPool, eval-mode BatchNorm over (C, N, H, W) feature maps |
//! | [`resnet`] | the ResNet-18 backbone (GroupNorm or BatchNorm) |
//! | [`rgb_encoder`] | crop → ResNet-18 → SpatialSoftmax → Linear; the cameras' condition |
//! | [`scheduler`] | DDPM and DDIM steps (diffusers' numerics) |
//! | [`consistency`] | Consistency Policy's student: EDM preconditioning, CTM jumps, 1–3 step sampling |
//! | [`normalizer`] | diffusion_policy's LinearNormalizer (affine per dimension) |
//! | [`policy`] | a checkpoint loaded for inference: raw observations in, an action chunk out |
pub mod checkpoint;
pub mod consistency;
pub mod conv2d;
pub mod cpu;
pub mod error;
pub mod kernels;
pub mod layers;
pub mod normalizer;
pub mod point_cloud;
pub mod policy;
pub mod resnet;
pub mod rgb_encoder;
pub mod scheduler;
pub mod tensor;
pub mod transformer;
pub mod unet1d;
pub mod weights;

pub use error::{Result, RuntimeError};
pub use kernels::gemm::{Backend, Exec, Precision};
pub use policy::NativePolicy;
