//! `tacfilm`: tactile-conditioned vision-language-action policies on any GPU.
//!
//! Layers (see docs/architecture.md):
//! - [`ops`]: the op interface the model is written against, implemented twice:
//!   [`gpu::GpuOps`] (hand-written WGSL kernels on wgpu) and [`cpu::CpuOps`] (the faer reference).
//! - [`parity`]: the harness that runs every op on both backends from the same inputs and
//!   compares them, forward and backward (used by `cargo test` in `kernels-test/` and by
//!   `tacfilm parity`).

pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod control;
pub mod cpu;
pub mod dataset;
pub mod dtype;
pub mod files;
pub mod gpu;
pub mod guard;
pub mod io;
pub mod kernel_check;
pub mod log;
pub mod memory;
pub mod model;
pub mod open_loop;
pub mod ops;
pub mod parity;
pub mod preprocess;
pub use dtype::quant;
pub mod load;
pub mod rng;
pub mod timing;
pub mod train;

pub use dtype::DType;
pub use ops::{Act, AttnParams, HostWeight, Ops, RopeParams};
