//! How much host memory a file may make us allocate.
//!
//! A model file, a config or a dataset's metadata claims sizes (tensor shapes, widths, frame
//! counts); what those sizes imply is checked against one budget before it is allocated, so a
//! hostile or mistaken file is refused with a line that says what it would cost, instead of
//! taking the machine into swap or the OOM killer. The budget is the memory the kernel reports
//! available (`MemAvailable`) when the check runs, or `TACFILM_MEMORY_BUDGET` when set
//! (`16G`, `512MiB`, `2000000000`; `unlimited` turns the check off).

use anyhow::{bail, Result};
use std::fmt;

/// The environment variable that sets the budget.
pub const BUDGET_ENV: &str = "TACFILM_MEMORY_BUDGET";

/// Where a budget came from: said in every refusal, so that the user knows what to change.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BudgetSource {
    /// The kernel's `MemAvailable` when the check ran.
    FreeMemory,
    /// `TACFILM_MEMORY_BUDGET`.
    Env,
    /// Neither: the machine does not report its free memory and no budget was set; nothing is
    /// refused by size (the per-field limits of the readers still apply).
    Unknown,
}

/// A number of bytes that allocations implied by a file may not exceed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MemoryBudget {
    /// `u64::MAX` for no limit.
    pub bytes: u64,
    pub source: BudgetSource,
}

/// `MemAvailable` from `/proc/meminfo`, in bytes (Linux); `None` elsewhere.
pub fn available() -> Option<u64> {
    let t = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = t.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

/// `16G`, `16GiB`, `512M`, `300k`, `2000000000` (bytes); suffixes are powers of 1024.
pub fn parse_bytes(s: &str) -> Result<u64> {
    let t = s.trim();
    let digits = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(digits);
    let shift = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 0,
        "k" | "kb" | "kib" => 10,
        "m" | "mb" | "mib" => 20,
        "g" | "gb" | "gib" => 30,
        "t" | "tb" | "tib" => 40,
        _ => bail!("{s:?} is not a size (a number of bytes, or with K, M, G or T after it)"),
    };
    let x: f64 = num.parse().map_err(|_| {
        anyhow::anyhow!("{s:?} is not a size (a number of bytes, or with K, M, G or T after it)")
    })?;
    let bytes = x * (1u64 << shift) as f64;
    anyhow::ensure!(
        bytes.is_finite() && bytes >= 1.0 && bytes < u64::MAX as f64,
        "{s:?} is not a size between 1 byte and 16 EiB"
    );
    Ok(bytes as u64)
}

/// `bytes` in the largest binary unit it reaches (B, KiB, MiB, GiB, TiB, PiB) and that unit.
pub fn binary_scaled(bytes: f64) -> (f64, &'static str) {
    const UNITS: [&str; 6] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB"];
    let (mut v, mut u) = (bytes, 0);
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    (v, UNITS[u])
}

/// Bytes as a person reads them: `1.5 GiB`, `300 MiB`, `12 KiB`, `17 bytes`.
pub fn human(bytes: u64) -> String {
    match binary_scaled(bytes as f64) {
        (_, "B") => format!("{bytes} bytes"),
        (x, unit) if x < 10.0 => format!("{x:.1} {unit}"),
        (x, unit) => format!("{x:.0} {unit}"),
    }
}

impl MemoryBudget {
    /// No limit.
    pub const UNLIMITED: MemoryBudget = MemoryBudget {
        bytes: u64::MAX,
        source: BudgetSource::Env,
    };

    /// `TACFILM_MEMORY_BUDGET` if set, else the machine's free memory now. A value that is not
    /// a size is an error, not ignored: a budget the user meant to set must not silently be
    /// something else.
    pub fn current() -> Result<Self> {
        match std::env::var(BUDGET_ENV) {
            Ok(v) if v.trim().eq_ignore_ascii_case("unlimited") => Ok(Self::UNLIMITED),
            Ok(v) => Ok(MemoryBudget {
                bytes: parse_bytes(&v).map_err(|e| anyhow::anyhow!("{BUDGET_ENV}: {e}"))?,
                source: BudgetSource::Env,
            }),
            Err(_) => Ok(match available() {
                Some(b) => MemoryBudget {
                    bytes: b,
                    source: BudgetSource::FreeMemory,
                },
                None => MemoryBudget {
                    bytes: u64::MAX,
                    source: BudgetSource::Unknown,
                },
            }),
        }
    }

    /// Refuse `need` bytes over the budget. `what` says what would be allocated
    /// (`"the weights of this checkpoint, kept in host memory by the CPU backend"`); the error
    /// adds both numbers and how to set the budget.
    pub fn check(&self, what: impl fmt::Display, need: u64) -> Result<()> {
        if need <= self.bytes {
            return Ok(());
        }
        bail!(
            "{what} would take {} ({need} bytes); the memory budget is {} ({self}): refused before \
             allocating. Free memory, or set {BUDGET_ENV} (e.g. {BUDGET_ENV}={}) if the machine \
             really has it",
            human(need),
            human(self.bytes),
            suggest(need)
        )
    }
}

/// A budget to suggest in a refusal: `need` rounded up to whole GiB (MiB below 1 GiB).
fn suggest(need: u64) -> String {
    let gib = 1u64 << 30;
    if need >= gib {
        format!("{}G", need.div_ceil(gib))
    } else {
        format!("{}M", need.div_ceil(1 << 20).max(1))
    }
}

impl fmt::Display for MemoryBudget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.source {
            BudgetSource::FreeMemory => f.write_str("the memory this machine has available now"),
            BudgetSource::Env => write!(f, "set by {BUDGET_ENV}"),
            BudgetSource::Unknown => f.write_str("unknown: this machine does not report it"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_in_powers_of_1024() {
        assert_eq!(parse_bytes("2000000000").unwrap(), 2_000_000_000);
        assert_eq!(parse_bytes("16G").unwrap(), 16 << 30);
        assert_eq!(parse_bytes("16 GiB").unwrap(), 16 << 30);
        assert_eq!(parse_bytes("512m").unwrap(), 512 << 20);
        assert_eq!(parse_bytes("1.5k").unwrap(), 1536);
        for bad in ["", "G", "-1", "0", "1e999", "12 parsecs", "nan"] {
            assert!(parse_bytes(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_refusal_says_what_how_much_and_how_to_change_it() {
        let b = MemoryBudget {
            bytes: 1 << 30,
            source: BudgetSource::FreeMemory,
        };
        assert!(b.check("x", 1 << 30).is_ok());
        let e = b
            .check("the weights", (3 << 30) + 1)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("the weights would take 3.0 GiB"), "{e}");
        assert!(e.contains("the memory budget is 1.0 GiB"), "{e}");
        assert!(e.contains("available now"), "{e}");
        assert!(e.contains("TACFILM_MEMORY_BUDGET=4G"), "{e}");
        assert!(MemoryBudget::UNLIMITED.check("x", u64::MAX).is_ok());
    }

    #[test]
    fn human_sizes() {
        assert_eq!(human(17), "17 bytes");
        assert_eq!(human(1536), "1.5 KiB");
        assert_eq!(human(300 << 20), "300 MiB");
    }
}
