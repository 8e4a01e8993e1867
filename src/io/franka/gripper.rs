//! The Franka Hand over its own connection (port 1338), run on a thread of its own so that a
//! slow grasp never holds up the arm's loop.

use super::*;
use ::franka::Gripper;
use anyhow::{anyhow, bail, Result};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// The Franka Hand on its own session. Its commands block until the fingers stop (a second or
/// so), far longer than a policy step, so they run on a thread of their own, and a second
/// thread keeps the latest width.
pub(super) struct GripperLink {
    /// Desired closed state; `None` until the first command.
    pub(super) want: Arc<(Mutex<Option<bool>>, Condvar)>,
    pub(super) closed: Option<bool>,
    pub(super) width_bits: Arc<AtomicU64>,
    pub(super) error: Arc<Mutex<Option<String>>>,
    pub(super) quit: Arc<AtomicBool>,
    pub(super) threads: Vec<JoinHandle<()>>,
}

impl GripperLink {
    pub(super) fn start(gripper: Gripper, speed: f64, force: f64) -> Result<GripperLink> {
        let gripper = Arc::new(gripper);
        let first = gripper
            .read_once()
            .map_err(|e| anyhow!("gripper: {}", franka_text(&e)))?;
        let max_width = if first.max_width > 0.0 {
            first.max_width
        } else {
            0.08
        };
        let want = Arc::new((Mutex::new(None::<bool>), Condvar::new()));
        let width_bits = Arc::new(AtomicU64::new(first.width.to_bits()));
        let error = Arc::new(Mutex::new(None));
        let quit = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        {
            let (g, w, e, q) = (
                gripper.clone(),
                width_bits.clone(),
                error.clone(),
                quit.clone(),
            );
            threads.push(
                std::thread::Builder::new()
                    .name("franka-gripper-state".into())
                    .spawn(move || {
                        while !q.load(Ordering::SeqCst) {
                            match g.read_once() {
                                Ok(s) => w.store(s.width.to_bits(), Ordering::SeqCst),
                                Err(err) => {
                                    *e.lock().unwrap() =
                                        Some(format!("gripper: {}", franka_text(&err)));
                                    return;
                                }
                            }
                            std::thread::sleep(Duration::from_millis(20));
                        }
                    })?,
            );
        }
        {
            let (g, want, e, q) = (gripper, want.clone(), error.clone(), quit.clone());
            threads.push(
                std::thread::Builder::new()
                    .name("franka-gripper-command".into())
                    .spawn(move || {
                        let mut done: Option<bool> = None;
                        loop {
                            let target = {
                                let (lock, cv) = &*want;
                                let mut w = lock.lock().unwrap();
                                while !q.load(Ordering::SeqCst) && (w.is_none() || *w == done) {
                                    w = cv.wait_timeout(w, Duration::from_millis(100)).unwrap().0;
                                }
                                if q.load(Ordering::SeqCst) {
                                    return;
                                }
                                w.unwrap()
                            };
                            // Closing is a grasp with wide tolerances: "holding something" and
                            // "closed on nothing" both count, only a failure to move is an error.
                            let r = if target {
                                g.grasp(0.0, speed, force, max_width, max_width).map(|_| ())
                            } else {
                                g.move_gripper(max_width, speed).map(|_| ())
                            };
                            if let Err(err) = r {
                                *e.lock().unwrap() =
                                    Some(format!("gripper: {}", franka_text(&err)));
                                return;
                            }
                            done = Some(target);
                        }
                    })?,
            );
        }
        Ok(GripperLink {
            want,
            closed: None,
            width_bits,
            error,
            quit,
            threads,
        })
    }

    pub(super) fn command(&mut self, g: f64) -> Result<()> {
        if let Some(e) = self.error.lock().unwrap().clone() {
            bail!(e);
        }
        // Hysteresis: a policy's gripper output hovering around one half must not chatter.
        let closed = match self.closed {
            Some(true) => g > 0.4,
            Some(false) => g >= 0.6,
            None => g >= 0.5,
        };
        if self.closed != Some(closed) {
            self.closed = Some(closed);
            let (lock, cv) = &*self.want;
            *lock.lock().unwrap() = Some(closed);
            cv.notify_all();
        }
        Ok(())
    }

    pub(super) fn width(&self) -> f64 {
        f64::from_bits(self.width_bits.load(Ordering::SeqCst))
    }
}

impl Drop for GripperLink {
    fn drop(&mut self) {
        self.quit.store(true, Ordering::SeqCst);
        self.want.1.notify_all();
        // Not joined: a thread inside a finger move returns when the move ends, and joining
        // it here would make dropping the robot wait on the hand.
        self.threads.clear();
    }
}
