//! The compute kernels: the packed matrix product every layer reduces to ([`gemm`]).
pub mod gemm;
