//! The last line of defence against a dependency that panics on input the project's own checks
//! let through (a parquet footer whose embedded Arrow schema names a type that does not exist,
//! say): [`untrusted`] runs a reader, turns a panic into an error naming the file, and keeps
//! the panic's message and backtrace off stderr, so a hostile file costs one line like any
//! other bad input.

use anyhow::{anyhow, Result};
use std::cell::Cell;
use std::sync::Once;

thread_local! {
    /// Set while [`untrusted`] runs on this thread: its panics are reported as errors instead.
    static QUIET: Cell<u32> = const { Cell::new(0) };
}

static HOOK: Once = Once::new();

/// Wraps the panic hook once: panics on a thread inside [`untrusted`] are not printed.
fn install_hook() {
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if QUIET.with(|q| q.get()) == 0 {
                previous(info);
            }
        }));
    });
}

/// Runs `f` (which reads untrusted bytes); a panic in it becomes the error
/// `WHAT: cannot be read (the reader panicked: MESSAGE)`.
pub fn untrusted<T>(what: &dyn std::fmt::Display, f: impl FnOnce() -> Result<T>) -> Result<T> {
    install_hook();
    QUIET.with(|q| q.set(q.get() + 1));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    QUIET.with(|q| q.set(q.get() - 1));
    match r {
        Ok(r) => r,
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "no message".to_string());
            Err(anyhow!(
                "{what}: cannot be read (the reader panicked: {})",
                msg.replace(['\n', '\r'], " ")
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_panic_is_an_error_naming_the_file() {
        let e = super::untrusted(&"x.parquet", || -> anyhow::Result<()> {
            panic!("not implemented: Type NONE")
        })
        .unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.starts_with("x.parquet: cannot be read") && e.contains("Type NONE"),
            "{e}"
        );
        assert_eq!(super::untrusted(&"y", || Ok(3)).unwrap(), 3);
    }
}
