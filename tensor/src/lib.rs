//! `tensor` — dense f32 tensors and the kernels that compute on them.
//!
//! A [`Tensor`] is a shape plus a contiguous row-major `Vec<f32>`; there are
//! no strides and no views that outlive a call. This crate knows nothing
//! about gradients: the `autodiff` crate records ops on a tape and calls the
//! kernels here for both the forward and the backward passes.
//!
//! Layout of the crate (one file per kernel family, API + kernel + tests):
//! - [`tensor`]: the type, constructors and materialising shape ops
//!   (reshape, permute, narrow, concat, index_select).
//! - [`matmul`]: GEMM on row-major slices (no copies): [`sgemm`] or faer, per shape and CPU.
//! - [`sgemm`]: our blocked GEMM (fp32: AVX-512 and AVX2 + FMA kernels; bf16 operands: AVX512-BF16 and portable kernels).
//! - [`bf16`]: bf16 rounding and the k-pair operand layout of the bf16 GEMM.
//! - [`elementwise`]: SIMD (`wide::f32x8`) maps and zips.
//! - [`reduce`]: deterministic sums / means / maxima, softmax families.
//! - [`conv`]: 2-d convolution forward, input-gradient and weight-gradient.
//! - [`norm`]: batch normalisation and FiLM kernels.
//! - [`loss`]: cross-entropy, MSE, hinge, cosine / L2-normalise kernels.
//! - [`rnn`]: fused LSTM / GRU cell kernels.
//! - `lanes`: partial AVX2 loads and stores (a row's last `n < 8` values) shared by conv and sgemm.
//! - [`pool`]: a size-keyed buffer pool so hot loops reuse memory.
//! - [`par`]: the thresholds and helpers that decide when to use rayon.
//! - [`policy`]: the kernel policy (which GEMM and convolution kernels run),
//!   set once per process.
//!
//! To add a kernel: put it in its family file with `#[track_caller]` shape
//! asserts and a unit test at the bottom of that file.

pub mod bf16;
pub mod conv;
pub mod direct;
pub mod elementwise;
#[cfg(target_arch = "x86_64")]
mod lanes;
pub mod loss;
pub mod matmul;
pub mod norm;
pub mod par;
pub mod policy;
pub mod pool;
pub mod reduce;
pub mod rnn;
pub mod sgemm;
#[allow(clippy::module_inception)]
pub mod tensor;
pub mod winograd;

pub use policy::{KernelPolicy, Kernels};
pub use pool::Pool;
pub use tensor::Tensor;
