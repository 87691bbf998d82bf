//! The preflight checklist both agents' `check` subcommands produce: lines of pass / info / warn
//! / fail, each with what was seen and, for a warning or failure, the fix. Pure data and its text
//! form ([`std::fmt::Display`]); the checks themselves live with each agent.

use std::fmt;

/// Outcome of one line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Fine.
    Pass,
    /// Informational: nothing to fix.
    Info,
    /// Worth knowing; does not fail the check.
    Warn,
    /// Must be fixed; the check exits non-zero.
    Fail,
}

impl Outcome {
    /// The printed tag.
    pub fn tag(self) -> &'static str {
        match self {
            Self::Pass => "PASS",
            Self::Info => "INFO",
            Self::Warn => "WARN",
            Self::Fail => "FAIL",
        }
    }
}

/// One checklist line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Line {
    /// What was checked.
    pub what: String,
    /// Result.
    pub outcome: Outcome,
    /// What was seen.
    pub detail: String,
    /// How to fix a failure or warning.
    pub fix: Option<String>,
}

impl Line {
    /// A line; `fix` is kept for any outcome but printed only under a warning or failure.
    pub fn new(what: &str, outcome: Outcome, detail: String, fix: Option<&str>) -> Line {
        Line {
            what: what.to_owned(),
            outcome,
            detail,
            fix: fix.map(str::to_owned),
        }
    }
}

/// The whole checklist.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// Lines in order.
    pub lines: Vec<Line>,
}

impl Report {
    /// Appends a line.
    pub fn push(&mut self, what: &str, outcome: Outcome, detail: String, fix: Option<&str>) {
        self.lines.push(Line::new(what, outcome, detail, fix));
    }

    /// Whether any line failed.
    pub fn failed(&self) -> bool {
        self.lines.iter().any(|l| l.outcome == Outcome::Fail)
    }

    /// The first line about `what`.
    pub fn line(&self, what: &str) -> Option<&Line> {
        self.lines.iter().find(|l| l.what == what)
    }
}

/// `PASS/INFO/WARN/FAIL  what: detail` a line, and `      fix: …` under a warning or failure.
impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for l in &self.lines {
            writeln!(f, "{}  {}: {}", l.outcome.tag(), l.what, l.detail)?;
            if let (Some(fix), Outcome::Warn | Outcome::Fail) = (&l.fix, l.outcome) {
                writeln!(f, "      fix: {fix}")?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prints_tags_details_and_fixes_only_where_they_matter() {
        let mut r = Report::default();
        r.push("a", Outcome::Pass, "fine".into(), Some("never shown"));
        r.push("b", Outcome::Warn, "slow".into(), Some("speed up"));
        r.push("c", Outcome::Fail, "down".into(), None);
        assert_eq!(
            r.to_string(),
            "PASS  a: fine\nWARN  b: slow\n      fix: speed up\nFAIL  c: down\n"
        );
        assert!(r.failed());
        assert_eq!(r.line("b").map(|l| l.outcome), Some(Outcome::Warn));
        assert!(!Report::default().failed());
    }
}
