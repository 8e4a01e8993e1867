//! The parity harness: every GPU kernel, forward and backward, against the CPU reference.
//!
//! In the style of llama.cpp's `test-backend-ops`: each case builds its inputs from one seed on
//! both backends, runs one op, and compares every output with NMSE `Σ(got−ref)²/Σref²` and
//! max-abs error against the op's thresholds, checks for NaN/Inf, and (with
//! `GpuOptions::guard`) for guard bytes around every output, so that an out-of-bounds write
//! fails the case. The harness is generic over the backend under test ([`crate::ops::Ops`] forward,
//! [`crate::ops::backward::Backward`] backward), so it also runs with the CPU on both sides.
//!
//! - [`tolerance`]: the thresholds and the comparison (a leaf the runtime may use);
//! - [`case`]: one [`Case`] per op, serving both directions: its shape, the dtype of the
//!   weight it reads, the gradients it asks for, its op and tolerance in each [`Mode`];
//! - [`cases`](mod@cases): the one list both run, the inference shapes then what training adds;
//! - [`forward`], [`backward`]: the two harnesses, generic over the backend, each running the
//!   list's cases that have an op in its direction;
//! - the report both fill ([`CaseResult`], [`Report`]).
//!
//! Used by `cargo test -p kernels-test` and by `tacfilm parity`.

pub mod backward;
pub mod case;
pub mod cases;
pub mod forward;
pub mod tolerance;

pub use case::{AttnShape, Case, Mode};
pub use forward::{cases, check_case, check_case_within, quantized_cases, run};
pub use tolerance::{compare, tolerance, Tolerance};

use serde::Serialize;

/// One output of a case (a backward op returns several: each gradient it was asked for).
#[derive(Clone, Debug, Serialize)]
pub struct OutputResult {
    pub name: String,
    pub rows: usize,
    pub cols: usize,
    pub nmse: f64,
    pub max_abs: f64,
    pub pass: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// The verdict on one case: `nmse` and `max_abs` are the worst over its outputs.
#[derive(Clone, Debug, Serialize)]
pub struct CaseResult {
    pub op: String,
    pub dtype: String,
    pub shape: String,
    pub nmse: f64,
    pub max_abs: f64,
    pub pass: bool,
    /// Wall time of the backend under test (upload, run, readback, guard checks).
    pub gpu_ms: f64,
    /// Per output, for a backward case; a forward case has one output, judged as the case.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub outputs: Option<Vec<OutputResult>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// What the backend under test runs on ([`crate::ops::Ops::describe`]).
    pub backend: String,
    pub cases: Vec<CaseResult>,
    pub passed: bool,
}
