//! The policy's latency in simulated time, for a lockstep simulator: a chunk requested at
//! simulated time `t` is handed to the loop at the first step at or after `t + latency`, where
//! the latency is fixed (`--latency-ms`, reproducible) or the inference's measured wall time.
//! The loop waits (in wall time) for the worker's answer, so a slow policy slows the run, never
//! the simulated arm's view of it.

use super::{Response, Worker};
use std::sync::mpsc::TryRecvError;

pub struct Inbox {
    latency_ms: Option<f64>,
    /// Simulated ns the request in flight went out at.
    sent_ns: Option<u64>,
    /// An answer waiting for its simulated arrival time.
    held: Option<(u64, Response)>,
}

impl Inbox {
    pub fn new(latency_ms: Option<f64>) -> Inbox {
        Inbox {
            latency_ms,
            sent_ns: None,
            held: None,
        }
    }

    /// A request went out at `now` (simulated ns).
    pub fn sent(&mut self, now: u64) {
        self.sent_ns = Some(now);
    }

    /// The answer due by `now`, as `try_recv` would give it in real time.
    pub fn poll(&mut self, w: &Worker, now: u64) -> Result<Response, TryRecvError> {
        if self.held.is_none() {
            if let Some(sent) = self.sent_ns.take() {
                let mut resp = w.rx.recv().map_err(|_| TryRecvError::Disconnected)?;
                let ms = self.latency_ms.unwrap_or(resp.inference_ms);
                // With a fixed latency the scheduler's lead sees it too: nothing depends on
                // the wall clock.
                resp.inference_ms = ms;
                self.held = Some((sent + (ms * 1e6).round() as u64, resp));
            }
        }
        match &self.held {
            Some((due, _)) if *due <= now => Ok(self.held.take().expect("held").1),
            _ => Err(TryRecvError::Empty),
        }
    }
}
