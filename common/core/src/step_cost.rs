//! What one environment step costs besides its arithmetic: nothing (the default), CPU work
//! (`busy`, like a simulator on the actor's core) or waiting (`wait`, like a simulator or a
//! robot behind a socket). Set by a domain file's `step_cost` key or an actor's `--step-cost`;
//! `scripts/scaling.sh` uses it to show what more actors buy (docs/scaling.md). It is not part
//! of the dynamics, so it stays out of the domain's fingerprint, and a chapter-6 run never has
//! one (`learner report` refuses such runs).

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use std::time::Duration;

/// How a step's cost is spent.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum CostKind {
    #[default]
    None,
    /// CPU work on the stepping thread: the step takes `micros` of that thread's CPU time, so
    /// on a crowded core it takes longer in wall time, as a simulator would.
    Busy,
    /// The thread sleeps `micros` of wall time and needs no core meanwhile.
    Wait,
}

impl CostKind {
    pub fn name(self) -> &'static str {
        match self {
            CostKind::None => "none",
            CostKind::Busy => "busy",
            CostKind::Wait => "wait",
        }
    }
}

/// The cost of every environment step. Written `none`, `busy:100us`, `wait:1ms` (microseconds
/// `us` or milliseconds `ms`); recorded in that form in summary.json and the actors' stats.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub struct StepCost {
    pub kind: CostKind,
    pub micros: u64,
}

/// Longer than this is a typo, not an environment (a 200-step episode would take 30 minutes).
const MAX_MICROS: u64 = 10_000_000;

impl StepCost {
    pub const NONE: StepCost = StepCost {
        kind: CostKind::None,
        micros: 0,
    };

    pub fn is_none(&self) -> bool {
        self.kind == CostKind::None
    }

    /// Spend one step's cost on the calling thread.
    pub fn pay(&self) {
        match self.kind {
            CostKind::None => {}
            CostKind::Wait => std::thread::sleep(Duration::from_micros(self.micros)),
            CostKind::Busy => spin_cpu(Duration::from_micros(self.micros)),
        }
    }
}

/// Burn `amount` of this thread's CPU time (time spent descheduled does not count).
fn spin_cpu(amount: Duration) {
    let start = thread_cpu_time();
    let mut x = 0u64;
    while thread_cpu_time().saturating_sub(start) < amount {
        for i in 0..64u64 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(i));
        }
    }
}

fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec to write into; CLOCK_THREAD_CPUTIME_ID exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        // Without a CPU clock, wall time is the best stand-in (only on exotic systems).
        static START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
        return START.get_or_init(std::time::Instant::now).elapsed();
    }
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

impl fmt::Display for StepCost {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.kind {
            CostKind::None => write!(f, "none"),
            kind if self.micros.is_multiple_of(1000) => {
                write!(f, "{}:{}ms", kind.name(), self.micros / 1000)
            }
            kind => write!(f, "{}:{}us", kind.name(), self.micros),
        }
    }
}

impl FromStr for StepCost {
    type Err = anyhow::Error;

    fn from_str(text: &str) -> Result<Self> {
        const FORM: &str =
            "write none, busy:DURATION or wait:DURATION with DURATION like 100us or 1ms";
        let text = text.trim();
        if text == "none" {
            return Ok(StepCost::NONE);
        }
        let Some((kind, duration)) = text.split_once(':') else {
            bail!("step cost {text:?}: {FORM}");
        };
        let kind = match kind.trim() {
            "busy" => CostKind::Busy,
            "wait" => CostKind::Wait,
            other => bail!("step cost {text:?}: unknown kind {other:?} ({FORM})"),
        };
        let duration = duration.trim();
        let (number, scale) = if let Some(n) = duration.strip_suffix("us") {
            (n, 1)
        } else if let Some(n) = duration.strip_suffix("ms") {
            (n, 1000)
        } else {
            bail!("step cost {text:?}: the duration needs a unit, us or ms ({FORM})");
        };
        let Ok(n) = number.trim().parse::<u64>() else {
            bail!("step cost {text:?}: {number:?} is not a whole number ({FORM})");
        };
        let micros = n.saturating_mul(scale);
        if micros == 0 {
            bail!("step cost {text:?}: a zero cost is written none");
        }
        if micros > MAX_MICROS {
            bail!(
                "step cost {text:?}: at most {}ms per step",
                MAX_MICROS / 1000
            );
        }
        Ok(StepCost { kind, micros })
    }
}

impl From<StepCost> for String {
    fn from(c: StepCost) -> String {
        c.to_string()
    }
}

impl TryFrom<String> for StepCost {
    type Error = anyhow::Error;
    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

/// clap value parser for `--step-cost`.
pub fn parse_step_cost(arg: &str) -> Result<StepCost, String> {
    arg.parse().map_err(|e: anyhow::Error| format!("{e:#}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn written_forms_parse_and_print_back() {
        for (text, kind, micros) in [
            ("none", CostKind::None, 0),
            ("busy:100us", CostKind::Busy, 100),
            ("wait:1ms", CostKind::Wait, 1000),
            ("busy:2500us", CostKind::Busy, 2500),
        ] {
            let c: StepCost = text.parse().unwrap();
            assert_eq!((c.kind, c.micros), (kind, micros), "{text}");
            assert_eq!(c.to_string().parse::<StepCost>().unwrap(), c);
        }
        assert_eq!(
            "wait:1000us".parse::<StepCost>().unwrap().to_string(),
            "wait:1ms"
        );
        assert_eq!(" busy : 7us ".parse::<StepCost>().unwrap().micros, 7);
    }

    #[test]
    fn malformed_costs_are_refused_with_the_reason() {
        for (text, reason) in [
            ("busy", "busy:DURATION"),
            ("spin:100us", "unknown kind"),
            ("wait:100", "needs a unit"),
            ("wait:1.5ms", "whole number"),
            ("busy:0us", "written none"),
            ("wait:20000ms", "at most"),
            ("", "busy:DURATION"),
        ] {
            let err = format!("{:#}", text.parse::<StepCost>().unwrap_err());
            assert!(
                err.contains(reason),
                "{text:?} gave {err:?}, expected {reason:?}"
            );
        }
    }

    #[test]
    fn serde_uses_the_written_form() {
        let c: StepCost = "busy:100us".parse().unwrap();
        assert_eq!(serde_json::to_string(&c).unwrap(), "\"busy:100us\"");
        let back: StepCost = serde_json::from_str("\"wait:1ms\"").unwrap();
        assert_eq!((back.kind, back.micros), (CostKind::Wait, 1000));
        assert!(serde_json::from_str::<StepCost>("\"wait:soon\"").is_err());
    }
}
