//! Range checks and the overflow-checked counts that bound what a config may claim.

use super::*;
use anyhow::{bail, ensure, Result};

// ---- checks ----

pub(super) fn check_size(at: &str, x: usize, lo: usize, hi: usize) -> Result<()> {
    ensure!(x >= lo, "{at} = {x} must be at least {lo}");
    ensure!(x <= hi, "{at} = {x} is above the limit of {hi}");
    Ok(())
}

/// `x` for an error line: plain, or in exponent form when very small or large.
pub(super) fn num<T: Copy + Into<f64> + std::fmt::Display + std::fmt::LowerExp>(x: T) -> String {
    let a = x.into().abs();
    if a == 0.0 || !a.is_finite() || (1e-3..1e5).contains(&a) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// Finite and within `lo ..= hi` (`lo` itself excluded unless `lo_inclusive`), compared in
/// the field's own precision.
pub(super) fn check_float<T>(at: &str, x: T, lo: T, hi: T, lo_inclusive: bool) -> Result<()>
where
    T: Copy + PartialOrd + Into<f64> + std::fmt::Display + std::fmt::LowerExp,
{
    let above_lo = if lo_inclusive { x >= lo } else { x > lo };
    ensure!(
        x.into().is_finite() && above_lo && x <= hi,
        "{at} = {} must be finite and in {}{}, {}]",
        num(x),
        if lo_inclusive { "[" } else { "(" },
        num(lo),
        num(hi)
    );
    Ok(())
}

pub(super) fn check_eps(at: &str, x: f32) -> Result<()> {
    check_float(at, x, MIN_EPS, MAX_EPS, true)
}

/// A sum of products that turns into "overflowed" instead of wrapping.
#[derive(Clone, Copy)]
pub(super) struct Count(pub(super) Option<u64>);

impl Count {
    pub(super) fn zero() -> Self {
        Count(Some(0))
    }

    pub(super) fn add(self, factors: &[usize]) -> Self {
        let p = factors
            .iter()
            .try_fold(1u64, |p, &x| p.checked_mul(x as u64));
        Count(self.0.zip(p).and_then(|(a, p)| a.checked_add(p)))
    }

    pub(super) fn times(self, x: usize) -> Self {
        Count(self.0.and_then(|a| a.checked_mul(x as u64)))
    }

    pub(super) fn plus(self, o: Count) -> Self {
        Count(self.0.zip(o.0).and_then(|(a, b)| a.checked_add(b)))
    }

    /// The count, or an error line: `what` describes it with the count filled in, and
    /// the limit is appended.
    pub(super) fn at_most(self, max: u64, what: impl FnOnce(String) -> String) -> Result<u64> {
        match self.0 {
            Some(n) if n <= max => Ok(n),
            Some(n) => bail!("{}, above the limit of {max}", what(n.to_string())),
            None => bail!(
                "{}, above the limit of {max}",
                what("more than 2^64".into())
            ),
        }
    }
}

/// The `tacfilm.json` names of a ViT's fields and what its role requires.
pub(super) struct VitKeys {
    pub(super) reg: &'static str,
    /// Towers stop one block before the last, so they need two.
    pub(super) min_depth: usize,
    pub(super) in_chans: usize,
}

pub(super) const TOWER_KEYS: VitKeys = VitKeys {
    reg: "reg_tokens",
    min_depth: 2,
    in_chans: 3,
};

pub(super) const TACTILE_KEYS: VitKeys = VitKeys {
    reg: "num_register_tokens",
    min_depth: 1,
    in_chans: TACTILE_CHANS,
};
