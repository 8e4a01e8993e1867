//! Numeric command-line values, checked where they enter: each numeric flag is parsed by
//! [`int`] or [`float`] with the range it accepts, so zero, negative, NaN, infinite and absurd
//! values are refused before any work, by an error that names the flag, the value and the
//! range. A test of the binary walks the whole command tree and holds every numeric flag to
//! this, so a flag added later is covered without anyone remembering to.

use clap::builder::TypedValueParser;
use clap::error::{ContextKind, ContextValue, ErrorKind};
use std::ffi::OsStr;
use std::fmt::Display;
use std::str::FromStr;

/// The words between which a refusal states the accepted range: `the range is LO to HI`.
pub const RANGE_WORDS: (&str, &str) = ("the range is ", " to ");

/// A number a flag may take.
pub trait Number:
    FromStr + PartialOrd + Display + std::fmt::Debug + Copy + Send + Sync + 'static
{
    /// Not NaN and not infinite (always, for integers).
    fn is_finite_number(&self) -> bool;
}

macro_rules! integer {
    ($($t:ty),*) => {$(
        impl Number for $t {
            fn is_finite_number(&self) -> bool {
                true
            }
        }
    )*};
}
integer!(u8, u16, u32, u64, usize, i32, i64);

impl Number for f64 {
    fn is_finite_number(&self) -> bool {
        self.is_finite()
    }
}

impl Number for f32 {
    fn is_finite_number(&self) -> bool {
        self.is_finite()
    }
}

/// Parses a number in `lo..=hi` (see [`int`], [`float`]).
#[derive(Clone, Copy, Debug)]
pub struct InRange<T> {
    lo: T,
    hi: T,
}

impl<T: Number> InRange<T> {
    /// The accepted range, inclusive.
    pub fn range(&self) -> (T, T) {
        (self.lo, self.hi)
    }

    /// Parses and checks `s`; the error says why, without the flag's name.
    pub fn check(&self, s: &str) -> Result<T, String> {
        let v: T = s.trim().parse().map_err(|_| "not a number".to_string())?;
        if !v.is_finite_number() {
            return Err("not a finite number".into());
        }
        if !(v >= self.lo && v <= self.hi) {
            return Err("out of range".into());
        }
        Ok(v)
    }
}

/// An integer flag in `lo..=hi`.
pub fn int<T: Number>(lo: T, hi: T) -> InRange<T> {
    InRange { lo, hi }
}

/// A floating-point flag in `lo..=hi`; NaN and infinities are always refused.
pub fn float<T: Number>(lo: T, hi: T) -> InRange<T> {
    InRange { lo, hi }
}

impl<T: Number + Clone> TypedValueParser for InRange<T> {
    type Value = T;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<T, clap::Error> {
        let s = value.to_string_lossy();
        self.check(&s).map_err(|why| {
            let flag = arg
                .map(|a| match a.get_long() {
                    Some(l) => format!("--{l}"),
                    None => a.get_id().to_string(),
                })
                .unwrap_or_else(|| "the value".to_string());
            let mut e = clap::Error::raw(
                ErrorKind::ValueValidation,
                format!(
                    // Debug: exponents for tiny and huge floats (1e-12, not 0.000000000001).
                    "invalid value '{s}' for '{flag}': {why}; {}{:?}{}{:?}\n",
                    RANGE_WORDS.0, self.lo, RANGE_WORDS.1, self.hi
                ),
            )
            .with_cmd(cmd);
            e.insert(ContextKind::InvalidArg, ContextValue::String(flag));
            e.insert(
                ContextKind::InvalidValue,
                ContextValue::String(s.to_string()),
            );
            e
        })
    }
}

/// The range a refusal states (`the range is LO to HI`), as text.
pub fn stated_range(message: &str) -> Option<(String, String)> {
    let (_, rest) = message.split_once(RANGE_WORDS.0)?;
    let (lo, rest) = rest.split_once(RANGE_WORDS.1)?;
    let hi = rest.split_whitespace().next()?;
    Some((lo.to_string(), hi.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusals_say_why_and_the_range() {
        let p = float(0.5, 100.0);
        assert_eq!(p.check("10"), Ok(10.0));
        assert_eq!(p.check("0.5"), Ok(0.5));
        for bad in [
            "NaN", "inf", "-inf", "0", "-1", "1e300", "100.0001", "x", "",
        ] {
            assert!(p.check(bad).is_err(), "{bad}");
        }
        let q = int(1u64, 1000);
        assert!(q.check("0").is_err() && q.check("-1").is_err() && q.check("1001").is_err());
        assert!(q.check("18446744073709551616").is_err());
        assert_eq!(q.check("1000"), Ok(1000));
        let cmd = clap::Command::new("t").arg(clap::Arg::new("hz").long("hz"));
        let arg = cmd.get_arguments().next().unwrap().clone();
        let e = p
            .parse_ref(&cmd, Some(&arg), OsStr::new("NaN"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("'--hz'") && e.contains("'NaN'"), "{e}");
        assert_eq!(stated_range(&e), Some(("0.5".into(), "100.0".into())));
    }
}
