//! Experiment specs: TOML, parsed strictly (unknown keys are errors), validated once
//! into a typed [`Spec`]. Every error names the file, the line and column, the key and
//! what is allowed.
//!
//! ```toml
//! name = "peg-slot-strategies"
//! task = "peg-slot"
//! seed = 1000000
//! trials = 200            # per arm; trial i starts from the same state in every arm
//! confidence = 0.9
//! batch = 10              # trials per job
//! keep = "failures"       # which episodes to keep as MCAP artifacts: all, failures, none
//!
//! [policies]              # paths relative to this file, or "sha256:<hex>"
//! base = "policies/base"
//!
//! [idle]
//! epsilon = 0.01
//!
//! [[arms]]
//! name = "base"
//! policy = "base"
//! strategy = { name = "base" }
//!
//! [[arms]]
//! name = "pip"
//! policy = "base"
//! strategy = { name = "pip", sigma = 0.9 }
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use toml::Spanned;

use crate::strategy::{IdleConfig, Strategy};

/// The known task names (the worker's `TASK_NAMES`, repeated here so that validation
/// stays pure; a test in the worker checks they agree).
pub const TASKS: [&str; 3] = ["peg-slot", "aloha-insertion", "aloha-transfer-cube"];

/// Which episodes are kept as artifacts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Keep {
    All,
    Failures,
    #[default]
    None,
}

impl Keep {
    pub fn keeps(&self, success: bool) -> bool {
        match self {
            Keep::All => true,
            Keep::Failures => !success,
            Keep::None => false,
        }
    }
}

/// Which interval the results report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntervalKind {
    #[default]
    Wilson,
    ClopperPearson,
}

/// How chunks are executed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExecutionSpec {
    #[serde(default = "default_open_loop")]
    pub open_loop: u32,
    /// ACT temporal ensembling weight; replaces the open loop when set.
    #[serde(default)]
    pub ensemble: Option<f64>,
    #[serde(default)]
    pub sample: bool,
}

fn default_open_loop() -> u32 {
    20
}

impl Default for ExecutionSpec {
    fn default() -> ExecutionSpec {
        ExecutionSpec { open_loop: default_open_loop(), ensemble: None, sample: false }
    }
}

/// One arm as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArm {
    name: Spanned<String>,
    policy: Spanned<String>,
    strategy: Spanned<Strategy>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpec {
    name: Spanned<String>,
    task: Spanned<String>,
    #[serde(default)]
    seed: u64,
    trials: Spanned<u32>,
    #[serde(default = "default_confidence")]
    confidence: Spanned<f64>,
    #[serde(default)]
    interval: IntervalKind,
    #[serde(default = "default_batch")]
    batch: Spanned<u32>,
    #[serde(default)]
    max_steps: Option<Spanned<u32>>,
    #[serde(default)]
    keep: Keep,
    policies: Spanned<BTreeMap<String, Spanned<String>>>,
    #[serde(default)]
    execution: ExecutionSpec,
    #[serde(default)]
    idle: Option<IdleConfig>,
    arms: Spanned<Vec<RawArm>>,
}

fn default_confidence() -> Spanned<f64> {
    Spanned::new(0..0, 0.9)
}

fn default_batch() -> Spanned<u32> {
    Spanned::new(0..0, 10)
}

/// A policy reference: a path (relative to the spec's directory) or an artifact hash.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyRef {
    Path(String),
    Artifact(String),
}

impl PolicyRef {
    fn parse(text: &str) -> Result<PolicyRef, String> {
        match text.strip_prefix("sha256:") {
            Some(hex) if hex.len() == 64 && hex.bytes().all(|b| b.is_ascii_hexdigit()) => {
                Ok(PolicyRef::Artifact(hex.to_ascii_lowercase()))
            }
            Some(hex) => Err(format!("`sha256:{hex}` is not a 64-digit hex SHA-256")),
            None if text.is_empty() => Err("an empty path".to_owned()),
            None => Ok(PolicyRef::Path(text.to_owned())),
        }
    }
}

/// One validated arm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Arm {
    pub name: String,
    /// Key into [`Spec::policies`].
    pub policy: String,
    pub strategy: Strategy,
}

/// A validated experiment spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spec {
    pub name: String,
    pub task: String,
    pub seed: u64,
    pub trials: u32,
    pub confidence: f64,
    pub interval: IntervalKind,
    pub batch: u32,
    pub max_steps: Option<u32>,
    pub keep: Keep,
    pub policies: BTreeMap<String, PolicyRef>,
    pub execution: ExecutionSpec,
    /// `None`: the task's default threshold with the PAC measure.
    pub idle: Option<IdleConfig>,
    pub arms: Vec<Arm>,
}

/// A spec error: where and what.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecError {
    pub origin: String,
    pub line: usize,
    pub column: usize,
    pub message: String,
}

impl std::fmt::Display for SpecError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}:{}: {}", self.origin, self.line, self.column, self.message)
    }
}

impl std::error::Error for SpecError {}

/// 1-based line and column of byte `offset` in `text`.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rfind('\n').map_or(offset, |nl| offset - nl - 1) + 1;
    (line, column)
}

/// Parses and validates a spec; `origin` (a file name) prefixes every error.
pub fn parse(origin: &str, text: &str) -> Result<Spec, SpecError> {
    let at = |span: std::ops::Range<usize>, message: String| {
        let (line, column) = line_col(text, span.start);
        SpecError { origin: origin.to_owned(), line, column, message }
    };
    let raw: RawSpec =
        toml::from_str(text).map_err(|e| at(e.span().unwrap_or(0..0), e.message().to_owned()))?;

    if !TASKS.contains(&raw.task.get_ref().as_str()) {
        return Err(at(
            raw.task.span(),
            format!("task = {:?} is unknown: expected one of {}", raw.task.get_ref(), TASKS.join(", ")),
        ));
    }
    if raw.name.get_ref().trim().is_empty() {
        return Err(at(raw.name.span(), "name is empty".to_owned()));
    }
    if *raw.trials.get_ref() == 0 {
        return Err(at(raw.trials.span(), "trials = 0: expected at least 1".to_owned()));
    }
    let confidence = *raw.confidence.get_ref();
    if !(confidence > 0.0 && confidence < 1.0) {
        return Err(at(
            raw.confidence.span(),
            format!("confidence = {confidence}: expected 0 < confidence < 1"),
        ));
    }
    if *raw.batch.get_ref() == 0 {
        return Err(at(raw.batch.span(), "batch = 0: expected at least 1 trial per job".to_owned()));
    }
    if let Some(m) = &raw.max_steps
        && *m.get_ref() == 0
    {
        return Err(at(m.span(), "max_steps = 0: expected at least 1".to_owned()));
    }
    if raw.execution.open_loop == 0 {
        return Err(at(0..0, "execution.open_loop = 0: expected at least 1".to_owned()));
    }
    if let Some(idle) = &raw.idle {
        idle.validate().map_err(|e| at(0..0, format!("[idle]: {e}")))?;
    }
    let mut policies = BTreeMap::new();
    for (key, value) in raw.policies.get_ref() {
        let policy = PolicyRef::parse(value.get_ref())
            .map_err(|e| at(value.span(), format!("policies.{key}: {e}: expected a path or sha256:<hex>")))?;
        policies.insert(key.clone(), policy);
    }
    if policies.is_empty() {
        return Err(at(raw.policies.span(), "[policies] is empty: name at least one policy".to_owned()));
    }
    if raw.arms.get_ref().is_empty() {
        return Err(at(raw.arms.span(), "arms is empty: define at least one [[arms]]".to_owned()));
    }
    let mut arms: Vec<Arm> = Vec::new();
    for arm in raw.arms.get_ref() {
        let name = arm.name.get_ref().clone();
        if name.trim().is_empty() {
            return Err(at(arm.name.span(), "arm name is empty".to_owned()));
        }
        if arms.iter().any(|a| a.name == name) {
            return Err(at(
                arm.name.span(),
                format!("arm {name:?} is defined twice: arm names must be unique"),
            ));
        }
        let policy = arm.policy.get_ref().clone();
        if !policies.contains_key(&policy) {
            let known: Vec<&str> = policies.keys().map(String::as_str).collect();
            return Err(at(
                arm.policy.span(),
                format!("arm {name:?}: policy = {policy:?} is not in [policies] ({})", known.join(", ")),
            ));
        }
        let strategy = arm.strategy.get_ref().clone();
        strategy.validate().map_err(|e| at(arm.strategy.span(), format!("arm {name:?}: {e}")))?;
        arms.push(Arm { name, policy, strategy });
    }
    Ok(Spec {
        name: raw.name.into_inner(),
        task: raw.task.into_inner(),
        seed: raw.seed,
        trials: raw.trials.into_inner(),
        confidence,
        interval: raw.interval,
        batch: raw.batch.into_inner(),
        max_steps: raw.max_steps.map(Spanned::into_inner),
        keep: raw.keep,
        policies,
        execution: raw.execution,
        idle: raw.idle,
        arms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "strategies"
task = "peg-slot"
seed = 7
trials = 20

[policies]
base = "policies/base"
other = "sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }

[[arms]]
name = "pip"
policy = "other"
strategy = { name = "pip", sigma = 0.9 }
"#;

    #[test]
    fn a_good_spec_with_defaults() {
        let spec = parse("good.toml", GOOD).unwrap();
        assert_eq!((spec.trials, spec.batch, spec.confidence, spec.keep), (20, 10, 0.9, Keep::None));
        assert_eq!(spec.policies["base"], PolicyRef::Path("policies/base".into()));
        assert!(matches!(spec.policies["other"], PolicyRef::Artifact(ref h) if h.len() == 64));
        assert_eq!(spec.arms[1].strategy.name(), "pip");
        assert_eq!(spec.execution, ExecutionSpec::default());
    }

    fn error(text: &str) -> String {
        parse("bad.toml", text).unwrap_err().to_string()
    }

    #[test]
    fn errors_name_file_line_key_and_allowed_values() {
        assert_eq!(
            error(&GOOD.replace("task = \"peg-slot\"", "task = \"peg\"")),
            "bad.toml:3:8: task = \"peg\" is unknown: expected one of peg-slot, aloha-insertion, aloha-transfer-cube"
        );
        let e = error(&GOOD.replace("seed = 7", "sede = 7"));
        assert!(e.starts_with("bad.toml:4:1: unknown field `sede`, expected one of"), "{e}");
        let e = error(&GOOD.replace("policy = \"other\"", "policy = \"missing\""));
        assert_eq!(e, "bad.toml:18:10: arm \"pip\": policy = \"missing\" is not in [policies] (base, other)");
        let e = error(&GOOD.replace("sigma = 0.9", "sigma = 1.9"));
        assert!(e.starts_with("bad.toml:19:12: arm \"pip\": pip: sigma = 1.9 is invalid"), "{e}");
        let e = error(&GOOD.replace("name = \"pip\"", "name = \"base\""));
        assert!(e.contains("arm \"base\" is defined twice"), "{e}");
        let e = error(&GOOD.replace("trials = 20", "trials = -1"));
        assert!(e.starts_with("bad.toml:5:10:"), "{e}");
        let e = error(&GOOD.replace("sha256:00", "sha256:zz"));
        assert!(
            e.contains("policies.other: `sha256:zz") && e.contains("expected a path or sha256:<hex>"),
            "{e}"
        );
    }

    #[test]
    fn line_and_column_are_one_based() {
        assert_eq!(line_col("ab\ncd", 0), (1, 1));
        assert_eq!(line_col("ab\ncd", 4), (2, 2));
    }

    #[test]
    fn keep_policies() {
        assert!(Keep::All.keeps(true) && Keep::Failures.keeps(false) && !Keep::Failures.keeps(true));
        assert!(!Keep::None.keeps(false));
    }
}
