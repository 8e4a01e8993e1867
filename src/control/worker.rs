//! The policy on its own thread: GPU backends are not shared across threads, and the control
//! loop must keep its rate while a chunk is inferred.

use crate::load::Checkpoint;
use crate::model::{ActionChunk, FilmNorms, Policy, StepInputs};
use crate::ops::Ops;
use anyhow::Result;
use std::sync::mpsc::{Receiver, Sender};
use std::time::Instant;

/// One inference request and its answer, across the worker thread.
pub struct Request {
    pub chunk: u64,
    pub inputs: StepInputs,
}

pub struct Response {
    pub chunk: u64,
    pub result: Result<(ActionChunk, Option<FilmNorms>)>,
    pub inference_ms: f64,
}

/// The policy running on its own thread (GPU backends are not shared across threads, and the
/// control loop must keep its rate while a chunk is inferred).
pub struct Worker {
    pub tx: Sender<Request>,
    pub rx: Receiver<Response>,
    /// How long the policy's warm-up step took before the worker reported ready.
    pub warmup_ms: f64,
}

/// Where the policy runs.
#[derive(Clone, Debug)]
pub enum DeviceChoice {
    Gpu(crate::gpu::GpuOptions),
    Cpu,
}

fn serve<O: Ops>(
    ops: &O,
    ck: &Checkpoint,
    film: bool,
    rx: std::sync::mpsc::Receiver<Request>,
    tx: std::sync::mpsc::Sender<Response>,
    ready: &std::sync::mpsc::Sender<Result<(String, f64)>>,
) {
    let bar = crate::load::LoadBar::new();
    let policy = Policy::load_observed(ops, &ck.store, &ck.cfg, ck.merge_lora, &bar);
    bar.finish(policy.is_ok());
    let policy = match policy {
        Ok(p) => p,
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    // One step on stand-in inputs of the checkpoint's shapes before the loop starts: it
    // compiles every pipeline and fills the buffer pool (seconds on a cold shader cache), so
    // the first real observation is served at steady-state latency.
    let warm = Instant::now();
    if let Err(e) = policy.step_with_film(ops, &StepInputs::stand_in(&ck.cfg), film) {
        let _ = ready.send(Err(e.context("warm-up step on stand-in inputs")));
        return;
    }
    let _ = ready.send(Ok((ops.describe(), warm.elapsed().as_secs_f64() * 1e3)));
    for req in rx {
        let t = Instant::now();
        let result = policy.step_with_film(ops, &req.inputs, film);
        let resp = Response {
            chunk: req.chunk,
            result,
            inference_ms: t.elapsed().as_secs_f64() * 1e3,
        };
        if tx.send(resp).is_err() {
            break;
        }
    }
}

/// Start the policy on its own thread; returns once it is loaded and has run one warm-up
/// step (or failed to).
pub fn spawn_worker(
    ck: Checkpoint,
    device: DeviceChoice,
    film_norms: bool,
) -> Result<(Worker, String, std::thread::JoinHandle<()>)> {
    let (req_tx, req_rx) = std::sync::mpsc::channel();
    let (resp_tx, resp_rx) = std::sync::mpsc::channel();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let handle = std::thread::Builder::new()
        .name("policy".into())
        .spawn(move || match device {
            DeviceChoice::Cpu => serve(
                &crate::cpu::CpuOps::new(),
                &ck,
                film_norms,
                req_rx,
                resp_tx,
                &ready_tx,
            ),
            DeviceChoice::Gpu(opts) => match crate::kernel_check::tuned(&opts) {
                Ok(ops) => serve(&ops, &ck, film_norms, req_rx, resp_tx, &ready_tx),
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            },
        })?;
    let (describe, warmup_ms) = ready_rx
        .recv()
        .map_err(|_| anyhow::anyhow!("the policy thread died while loading"))??;
    Ok((
        Worker {
            tx: req_tx,
            rx: resp_rx,
            warmup_ms,
        },
        describe,
        handle,
    ))
}
