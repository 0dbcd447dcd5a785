//! The memory budget: every allocation sized by user input (particle counts, support sizes, the
//! reference grid) is estimated and checked against it before it is made, so that a request the
//! machine cannot hold exits with code 2 and a message instead of aborting in the allocator.
//!
//! The budget is `--max-memory` (bytes, or with a suffix K, M, G, T: powers of 1024), by default
//! half of the machine's physical memory (`MemTotal` of `/proc/meminfo`; 4 GiB where it cannot be
//! read).

/// A memory budget in bytes, and where it came from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Budget {
    /// Bytes the run may allocate.
    pub bytes: f64,
    /// Whether the user gave it.
    pub explicit: bool,
}

/// Parses `4096`, `512M`, `2G`, `1.5T` (powers of 1024).
pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (num, mult) = match t.chars().last() {
        Some(c @ ('k' | 'K' | 'm' | 'M' | 'g' | 'G' | 't' | 'T')) => {
            let p = match c.to_ascii_uppercase() {
                'K' => 1,
                'M' => 2,
                'G' => 3,
                _ => 4,
            };
            (&t[..t.len() - 1], 1024f64.powi(p))
        }
        _ => (t, 1.0),
    };
    match num.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v * mult < 1.8e19 => Ok((v * mult) as u64),
        _ => Err(format!("`{s}` is not a memory size (bytes, or with K, M, G or T)")),
    }
}

fn physical_memory() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024.0)
}

/// Human-readable bytes.
pub fn show(bytes: f64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = bytes;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 { format!("{v:.0} B") } else { format!("{v:.1} {}", UNITS[u]) }
}

impl Budget {
    /// The budget of `--max-memory`, or half the machine's memory.
    pub fn new(max_memory: Option<u64>) -> Self {
        match max_memory {
            Some(b) => Budget { bytes: b as f64, explicit: true },
            None => Budget { bytes: 0.5 * physical_memory().unwrap_or(8.0 * 1024f64.powi(3)), explicit: false },
        }
    }

    /// Refuses `bytes` (an estimate) for `what` when it exceeds the budget.
    pub fn check(&self, what: &str, bytes: f64) -> Result<(), String> {
        if bytes.is_finite() && bytes <= self.bytes {
            return Ok(());
        }
        let whose = if self.explicit {
            "the --max-memory budget"
        } else {
            "the default budget (half the machine's memory; --max-memory)"
        };
        Err(format!("{what} would need about {}, more than {whose} of {}", show(bytes), show(self.bytes)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_and_the_budget_refuses_what_exceeds_it() {
        assert_eq!(parse_size("4096").unwrap(), 4096);
        assert_eq!(parse_size("2K").unwrap(), 2048);
        assert_eq!(parse_size("1.5G").unwrap(), 1_610_612_736);
        for bad in ["", "x", "-1G", "0", "1e30T", "NaN"] {
            assert!(parse_size(bad).is_err(), "{bad}");
        }
        let b = Budget::new(Some(1 << 20));
        assert!(b.check("a table", 1e6).is_ok());
        let e = b.check("the stencils", 3e9).unwrap_err();
        assert!(e.contains("2.8 GiB") && e.contains("1.0 MiB") && e.contains("--max-memory"), "{e}");
        assert!(b.check("x", f64::INFINITY).is_err());
    }
}
