//! When to ask for the next chunk and which action runs at each control step.
//!
//! A chunk of K actions executes at the control rate while the next one is inferred, so the
//! policy's latency is hidden as long as it is shorter than the chunk. The next request goes out
//! early enough to arrive just as the current chunk runs out: `lead` steps before its end, with
//! `lead` taken from the last inference's duration. When no action is ready the loop holds.

/// One action to execute, with where it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct ScheduledAction {
    pub chunk: u64,
    pub index: usize,
    pub action: Vec<f32>,
}

/// What became of an inferred chunk handed to [`ChunkScheduler::deliver`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Delivery {
    /// Queued: it runs when the current chunk ends (at once if none is running).
    Queued,
    /// Not the answer to the request in flight (an abandoned or repeated request): dropped.
    Discarded(String),
}

/// Why a step has no action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Idle {
    /// No chunk has arrived yet.
    WaitingForFirstChunk,
    /// The current chunk ran out before the next one arrived.
    Overrun,
}

impl Idle {
    pub fn reason(self) -> &'static str {
        match self {
            Idle::WaitingForFirstChunk => "waiting for the first chunk",
            Idle::Overrun => "inference overrun: no action ready",
        }
    }
}

pub struct ChunkScheduler {
    hz: f64,
    /// Actions of each chunk to execute before switching (None: all of it).
    execute_steps: Option<usize>,
    /// The chunk being executed and the index of its next action.
    current: Option<(u64, Vec<Vec<f32>>, usize)>,
    /// The request in flight.
    pending: Option<u64>,
    /// An arrived chunk waiting for the current one to end.
    ready: Option<(u64, Vec<Vec<f32>>)>,
    next_id: u64,
    last_inference_ms: f64,
    started: u64,
}

impl ChunkScheduler {
    pub fn new(hz: f64, execute_steps: Option<usize>) -> Self {
        ChunkScheduler {
            hz,
            execute_steps,
            current: None,
            pending: None,
            ready: None,
            next_id: 0,
            last_inference_ms: 0.0,
            started: 0,
        }
    }

    /// Actions of a chunk of `len` that execute: at least one, at most the chunk.
    fn execute(&self, len: usize) -> usize {
        self.execute_steps.unwrap_or(len).max(1).min(len)
    }

    /// Actions of the current chunk still to execute.
    pub fn remaining(&self) -> usize {
        self.current
            .as_ref()
            .map_or(0, |(_, a, i)| self.execute(a.len()).saturating_sub(*i))
    }

    /// Steps before the end of the current chunk at which the next request must go out for its
    /// answer to arrive in time: the last inference's duration in steps, plus one.
    pub fn lead(&self) -> usize {
        ((self.last_inference_ms / 1e3) * self.hz).ceil() as usize + 1
    }

    /// Whether a request should go out now.
    pub fn wants_request(&self) -> bool {
        self.pending.is_none() && self.ready.is_none() && self.remaining() <= self.lead()
    }

    /// Records that a request went out; returns its chunk id.
    pub fn requested(&mut self) -> u64 {
        let id = self.next_id;
        self.pending = Some(id);
        self.next_id += 1;
        id
    }

    /// The request in flight, if any.
    pub fn pending(&self) -> Option<u64> {
        self.pending
    }

    /// Hands over an inferred chunk (`inference_ms` times the next lead).
    pub fn deliver(&mut self, chunk: u64, actions: Vec<Vec<f32>>, inference_ms: f64) -> Delivery {
        if self.pending != Some(chunk) {
            return Delivery::Discarded(format!(
                "chunk {chunk} arrived but {} was requested",
                self.pending
                    .map_or_else(|| "none".to_string(), |p| p.to_string())
            ));
        }
        self.pending = None;
        self.last_inference_ms = inference_ms;
        if actions.is_empty() {
            return Delivery::Discarded(format!("chunk {chunk} has no actions"));
        }
        self.ready = Some((chunk, actions));
        Delivery::Queued
    }

    /// A teleoperated step: one action, executed now (no policy, no requests).
    pub fn teleop(&mut self, action: Vec<f32>) {
        self.current = Some((u64::MAX, vec![action], 0));
        self.started = self.started.max(1);
    }

    /// Switches to a waiting chunk when the current one has run out.
    pub fn switch_if_done(&mut self) {
        if self.remaining() == 0 {
            if let Some((id, acts)) = self.ready.take() {
                self.current = Some((id, acts, 0));
                self.started += 1;
            }
        }
    }

    /// The action for this step, or why there is none.
    pub fn next_action(&mut self) -> Result<ScheduledAction, Idle> {
        self.switch_if_done();
        let idle = if self.started == 0 {
            Idle::WaitingForFirstChunk
        } else {
            Idle::Overrun
        };
        let limit = self.current.as_ref().map(|(_, a, _)| self.execute(a.len()));
        match (self.current.as_mut(), limit) {
            (Some((id, acts, i)), Some(n)) if *i < n => {
                *i += 1;
                Ok(ScheduledAction {
                    chunk: *id,
                    index: *i - 1,
                    action: acts[*i - 1].clone(),
                })
            }
            _ => Err(idle),
        }
    }

    /// Chunks that have started executing.
    pub fn chunks_started(&self) -> u64 {
        self.started
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(id: u64, k: usize) -> Vec<Vec<f32>> {
        (0..k).map(|i| vec![id as f32, i as f32]).collect()
    }

    #[test]
    fn the_first_chunk_is_requested_at_once_and_steps_wait_for_it() {
        let mut s = ChunkScheduler::new(10.0, None);
        assert!(s.wants_request());
        assert_eq!(s.next_action(), Err(Idle::WaitingForFirstChunk));
        let id = s.requested();
        assert!(
            !s.wants_request(),
            "a second request while one is in flight"
        );
        assert_eq!(s.next_action(), Err(Idle::WaitingForFirstChunk));
        assert_eq!(s.deliver(id, chunk(id, 4), 50.0), Delivery::Queued);
        let a = s.next_action().unwrap();
        assert_eq!((a.chunk, a.index), (id, 0));
        assert_eq!(s.chunks_started(), 1);
    }

    #[test]
    fn the_next_request_leaves_as_early_as_the_last_inference_took() {
        // 250 ms at 10 Hz: 3 steps of inference, plus one step of margin.
        let mut s = ChunkScheduler::new(10.0, None);
        let id = s.requested();
        s.deliver(id, chunk(id, 8), 250.0);
        assert_eq!(s.lead(), 4);
        let mut asked_at = None;
        for step in 0..8 {
            s.next_action().unwrap();
            if asked_at.is_none() && s.wants_request() {
                asked_at = Some(step);
            }
        }
        // After step 3 four actions remain: that is when the request goes out.
        assert_eq!(asked_at, Some(3));
        // A fast policy is asked only in the last steps.
        let mut s = ChunkScheduler::new(10.0, None);
        let id = s.requested();
        s.deliver(id, chunk(id, 8), 10.0);
        assert_eq!(s.lead(), 2);
        for _ in 0..5 {
            s.next_action().unwrap();
            assert!(!s.wants_request());
        }
        s.next_action().unwrap();
        assert!(s.wants_request());
    }

    #[test]
    fn an_overrun_holds_until_the_next_chunk_and_then_resumes() {
        let mut s = ChunkScheduler::new(10.0, None);
        let a = s.requested();
        s.deliver(a, chunk(a, 2), 10.0);
        s.next_action().unwrap();
        s.next_action().unwrap();
        let b = s.requested();
        assert_eq!(s.next_action(), Err(Idle::Overrun));
        assert_eq!(s.next_action(), Err(Idle::Overrun));
        s.deliver(b, chunk(b, 2), 300.0);
        let next = s.next_action().unwrap();
        assert_eq!((next.chunk, next.index), (b, 0));
        assert_eq!(next.action, vec![b as f32, 0.0]);
    }

    #[test]
    fn a_chunk_that_was_not_requested_is_discarded() {
        let mut s = ChunkScheduler::new(10.0, None);
        assert!(matches!(
            s.deliver(7, chunk(7, 3), 10.0),
            Delivery::Discarded(_)
        ));
        let a = s.requested();
        // A reply to an older request arriving late changes nothing.
        assert!(matches!(
            s.deliver(a + 5, chunk(9, 3), 10.0),
            Delivery::Discarded(_)
        ));
        assert_eq!(s.pending(), Some(a));
        assert_eq!(s.next_action(), Err(Idle::WaitingForFirstChunk));
        // An empty chunk is no chunk.
        assert!(matches!(
            s.deliver(a, Vec::new(), 10.0),
            Delivery::Discarded(_)
        ));
        assert_eq!(s.next_action(), Err(Idle::WaitingForFirstChunk));
    }

    #[test]
    fn a_waiting_chunk_runs_only_when_the_current_one_ends() {
        let mut s = ChunkScheduler::new(10.0, Some(3));
        let a = s.requested();
        s.deliver(a, chunk(a, 8), 500.0);
        s.next_action().unwrap();
        let b = s.requested();
        s.deliver(b, chunk(b, 8), 500.0);
        // execute_steps = 3: actions 1 and 2 of the first chunk, then the second begins.
        assert_eq!(s.next_action().unwrap().chunk, a);
        assert_eq!(s.next_action().unwrap().chunk, a);
        let n = s.next_action().unwrap();
        assert_eq!((n.chunk, n.index), (b, 0));
        assert_eq!(s.chunks_started(), 2);
    }
}
