//! Layer 1 of mdn-priors (docs/architecture.md): the numeric kernels over plain slices. One CPU
//! detection ([`cpu`]), the packing-free f32 products ([`gemm`]), the bias gradients' row sums
//! ([`rowsum`]) and a tanh with the same bits on every machine ([`tanh`]). Knows nothing of networks, domains or transport.

pub mod cpu;
pub mod gemm;
#[cfg(feature = "profile")]
pub mod profile;
pub mod rowsum;
pub mod tanh;
