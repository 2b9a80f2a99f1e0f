//! Rollout strategies as data: which one, with which parameters, and the idle
//! detector every strategy records with (PIP also acts on it).
//!
//! The same types are read from experiment specs (TOML tables with a `name` key) and
//! from the command line (`NAME[:KEY=VALUE,...]`, see [`parse`]); both go through serde
//! with unknown keys refused, then [`Strategy::validate`], whose errors name the
//! strategy, the field, the value and what is allowed.
//!
//! Deserialising a [`Strategy`] or an [`IdleConfig`] checks it: a job, a spec or a
//! result read from JSON cannot hold one out of range. The spec parser and [`parse`]
//! read them through [`Unchecked`] and check them themselves, to name the arm, the
//! position or the command-line text in the error.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::idle::{IdleDetector, Measure};
use crate::limits;

/// The strategy names, in the order summaries list them.
pub const NAMES: [&str; 5] = ["base", "pip", "noise", "rnd", "pause-filtered"];

/// How the executed action is chosen at each step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
// `remote = "Self"`: the derives become inherent functions, and the trait impls below
// add the range checks to deserialising.
#[serde(remote = "Self")]
#[serde(tag = "name", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Strategy {
    /// The policy as is.
    Base,
    /// Pause-induced perturbations on detected idling.
    Pip {
        /// What replaces the policy's actions while perturbing.
        #[serde(default)]
        perturbation: PerturbationKind,
        /// Weight of the current joints in `sigma * s_t + (1 - sigma) * s_0` (home).
        #[serde(default = "default_sigma")]
        sigma: f64,
        /// Control steps a perturbation lasts.
        #[serde(default = "default_perturb_steps")]
        steps: u32,
        /// Steps after a perturbation during which the detector cannot fire again.
        #[serde(default = "default_cooldown")]
        cooldown: u32,
        /// Retreat: the sites (or bodies) to move; default: the task's end effectors.
        #[serde(default)]
        sites: Vec<String>,
        /// Retreat: the world-frame offset each site moves by, metres.
        #[serde(default = "default_offset")]
        offset: [f64; 3],
    },
    /// Epsilon-greedy Gaussian action noise.
    Noise {
        /// Probability that a step's action gets noise.
        #[serde(default = "default_noise_probability")]
        probability: f64,
        /// Noise standard deviation in units of each action coordinate's training std.
        #[serde(default = "default_noise_std")]
        std: f64,
    },
    /// Random Network Distillation: execute the most novel of K sampled chunks.
    Rnd {
        #[serde(default = "default_rnd_samples")]
        samples: u32,
        /// Hidden width of the target and predictor networks.
        #[serde(default = "default_rnd_hidden")]
        hidden: u32,
        /// Output (feature) width of both networks.
        #[serde(default = "default_rnd_features")]
        features: u32,
        /// Adam learning rate of the predictor.
        #[serde(default = "default_rnd_lr")]
        lr: f64,
    },
    /// The pause-filtered baseline: a policy trained with `--filter-small-actions`, run
    /// with a longer open loop (paper: 40).
    PauseFiltered {
        #[serde(default = "default_filtered_open_loop")]
        open_loop: u32,
    },
}

/// What a PIP perturbation executes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PerturbationKind {
    /// `sigma * s_joints_t + (1 - sigma) * s_joints_0`, towards the initial joints.
    #[default]
    Home,
    /// Move end-effector sites by `offset` over `steps` (site Jacobians, damped least
    /// squares), from the last executed action.
    Retreat,
}

fn default_sigma() -> f64 {
    0.6
}
fn default_perturb_steps() -> u32 {
    10
}
fn default_cooldown() -> u32 {
    20
}
fn default_offset() -> [f64; 3] {
    [0.0, 0.0, 0.05]
}
fn default_noise_probability() -> f64 {
    0.2
}
fn default_noise_std() -> f64 {
    0.1
}
fn default_rnd_samples() -> u32 {
    8
}
fn default_rnd_hidden() -> u32 {
    64
}
fn default_rnd_features() -> u32 {
    16
}
fn default_rnd_lr() -> f64 {
    1e-3
}
fn default_filtered_open_loop() -> u32 {
    40
}

/// A parameter outside its allowed range.
#[derive(Debug, Clone, PartialEq)]
pub struct InvalidParameter {
    pub strategy: &'static str,
    pub field: &'static str,
    pub value: String,
    pub allowed: String,
}

impl std::fmt::Display for InvalidParameter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let InvalidParameter { strategy, field, value, allowed } = self;
        write!(f, "{strategy}: {field} = {value} is invalid: expected {allowed}")
    }
}

impl std::error::Error for InvalidParameter {}

fn check(
    ok: bool,
    strategy: &'static str,
    field: &'static str,
    value: impl std::fmt::Debug,
    allowed: &str,
) -> Result<(), InvalidParameter> {
    if ok {
        Ok(())
    } else {
        Err(InvalidParameter { strategy, field, value: format!("{value:?}"), allowed: allowed.to_owned() })
    }
}

/// A count within `min..=max` (see [`crate::limits`]).
fn check_count(
    strategy: &'static str,
    field: &'static str,
    value: u32,
    min: u32,
    max: u32,
) -> Result<(), InvalidParameter> {
    check((min..=max).contains(&value), strategy, field, value, &format!("{min} to {max}"))
}

impl Strategy {
    pub fn name(&self) -> &'static str {
        match self {
            Strategy::Base => "base",
            Strategy::Pip { .. } => "pip",
            Strategy::Noise { .. } => "noise",
            Strategy::Rnd { .. } => "rnd",
            Strategy::PauseFiltered { .. } => "pause-filtered",
        }
    }

    /// Checks every parameter's range.
    pub fn validate(&self) -> Result<(), InvalidParameter> {
        let name = self.name();
        match self {
            Strategy::Base => Ok(()),
            Strategy::Pip { sigma, steps, offset, .. } => {
                check((0.0..=1.0).contains(sigma), name, "sigma", sigma, "0 <= sigma <= 1 (paper: 0.6)")?;
                check_count(name, "steps", *steps, 1, limits::STEPS)?;
                check(offset.iter().all(|x| x.is_finite()), name, "offset", offset, "finite metres")
            }
            Strategy::Noise { probability, std } => {
                check((0.0..=1.0).contains(probability), name, "probability", probability, "0..=1")?;
                check(std.is_finite() && *std > 0.0, name, "std", std, "a positive number")
            }
            Strategy::Rnd { samples, hidden, features, lr } => {
                check_count(name, "samples", *samples, 2, limits::RND_SAMPLES)?;
                check_count(name, "hidden", *hidden, 1, limits::WIDTH)?;
                check_count(name, "features", *features, 1, limits::WIDTH)?;
                check(lr.is_finite() && *lr > 0.0, name, "lr", lr, "a positive number")
            }
            Strategy::PauseFiltered { open_loop } => {
                check_count(name, "open_loop", *open_loop, 1, limits::CHUNK)
            }
        }
    }

    /// A short label with the parameters that differ between runs, e.g.
    /// `pip(home, sigma 0.6, 10 steps)`.
    pub fn label(&self) -> String {
        match self {
            Strategy::Base => "base".to_owned(),
            Strategy::Pip { perturbation: PerturbationKind::Home, sigma, steps, .. } => {
                format!("pip(home, sigma {sigma}, {steps} steps)")
            }
            Strategy::Pip { perturbation: PerturbationKind::Retreat, offset, steps, .. } => {
                format!("pip(retreat {offset:?} m, {steps} steps)")
            }
            Strategy::Noise { probability, std } => format!("noise(p {probability}, std {std})"),
            Strategy::Rnd { samples, .. } => format!("rnd(K {samples})"),
            Strategy::PauseFiltered { open_loop } => format!("pause-filtered(open loop {open_loop})"),
        }
    }
}

/// Which motion measure the detector uses (see [`crate::idle`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MeasureName {
    Step,
    Chunk,
    Prediction,
}

/// The idle detector's settings. Defaults: the paper's PAC setting (pose change across
/// 20-step chunks under 0.06 for more than 8 steps).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(remote = "Self")]
#[serde(deny_unknown_fields)]
pub struct IdleConfig {
    #[serde(default = "default_measure")]
    pub measure: MeasureName,
    /// Chunk length of the chunk measure, in steps.
    #[serde(default = "default_chunk")]
    pub chunk: u32,
    #[serde(default = "default_epsilon")]
    pub epsilon: f64,
    #[serde(default = "default_t")]
    pub t: u32,
}

fn default_measure() -> MeasureName {
    MeasureName::Chunk
}
fn default_chunk() -> u32 {
    20
}
fn default_epsilon() -> f64 {
    0.06
}
fn default_t() -> u32 {
    8
}

impl Default for IdleConfig {
    fn default() -> IdleConfig {
        IdleConfig {
            measure: default_measure(),
            chunk: default_chunk(),
            epsilon: default_epsilon(),
            t: default_t(),
        }
    }
}

impl IdleConfig {
    pub fn validate(&self) -> Result<(), InvalidParameter> {
        let s = "idle detector";
        check(
            self.epsilon.is_finite() && self.epsilon > 0.0,
            s,
            "epsilon",
            self.epsilon,
            "a positive number",
        )?;
        check_count(s, "chunk", self.chunk, 1, limits::CHUNK)?;
        check_count(s, "t", self.t, 0, limits::STEPS)
    }

    pub fn measure(&self) -> Measure {
        match self.measure {
            MeasureName::Step => Measure::Step,
            MeasureName::Chunk => Measure::Chunk { len: self.chunk },
            MeasureName::Prediction => Measure::Prediction,
        }
    }

    pub fn detector(&self) -> IdleDetector {
        IdleDetector::new(self.measure(), self.epsilon, self.t)
    }
}

/// Serialising and deserialising with the range checks: what every reader of these
/// types gets, but for the two that read them [`Unchecked`].
macro_rules! checked_serde {
    ($ty:ident) => {
        impl Serialize for $ty {
            fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
                $ty::serialize(self, serializer)
            }
        }

        impl<'de> Deserialize<'de> for $ty {
            fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<$ty, D::Error> {
                let value = $ty::deserialize(deserializer)?;
                value.validate().map_err(serde::de::Error::custom)?;
                Ok(value)
            }
        }

        impl<'de> Deserialize<'de> for Unchecked<$ty> {
            fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Unchecked<$ty>, D::Error> {
                $ty::deserialize(deserializer).map(Unchecked)
            }
        }
    };
}

/// A value read without its range checks, by a reader that checks it next with more
/// context for the error (the spec parser: the arm and the position).
#[derive(Debug, Clone)]
pub struct Unchecked<T>(pub T);

checked_serde!(Strategy);
checked_serde!(IdleConfig);

/// Why a command-line strategy cannot be read.
#[derive(Debug, Clone, PartialEq)]
pub enum ParseError {
    /// `KEY=VALUE` without the `=`.
    NotKeyValue {
        text: String,
        item: String,
    },
    /// serde refused it: unknown name or key, wrong type.
    Invalid {
        text: String,
        message: String,
    },
    Parameter {
        text: String,
        error: InvalidParameter,
    },
}

impl std::fmt::Display for ParseError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParseError::NotKeyValue { text, item } => {
                write!(f, "strategy `{text}`: `{item}` is not KEY=VALUE")
            }
            ParseError::Invalid { text, message } => write!(
                f,
                "strategy `{text}`: {message} (strategies: {}; form: NAME[:KEY=VALUE,...])",
                NAMES.join(", ")
            ),
            ParseError::Parameter { text, error } => write!(f, "strategy `{text}`: {error}"),
        }
    }
}

impl std::error::Error for ParseError {}

/// Splits `a=1,b=[1,2],c=x` at the commas outside brackets.
fn split_items(text: &str) -> Vec<&str> {
    let (mut items, mut depth, mut start) = (Vec::new(), 0i32, 0);
    for (i, c) in text.char_indices() {
        match c {
            '[' => depth += 1,
            ']' => depth -= 1,
            ',' if depth == 0 => {
                items.push(&text[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    items.push(&text[start..]);
    items.into_iter().filter(|s| !s.trim().is_empty()).collect()
}

/// A value as TOML (numbers, booleans, quoted strings, arrays); a bare word is a
/// string, and a bracketed list of bare words a list of strings.
fn parse_value(text: &str) -> toml::Value {
    let text = text.trim();
    if let Ok(value) = text.parse::<toml::Value>() {
        return value;
    }
    if let Ok(table) = format!("v = {text}").parse::<toml::Table>()
        && let Some(value) = table.get("v")
    {
        return value.clone();
    }
    if let Some(inner) = text.strip_prefix('[').and_then(|t| t.strip_suffix(']')) {
        return toml::Value::Array(split_items(inner).into_iter().map(parse_value).collect());
    }
    toml::Value::String(text.to_owned())
}

/// Reads `NAME[:KEY=VALUE,...]`, e.g. `pip:sigma=0.8,steps=5` or
/// `pip:perturbation=retreat,sites=[grip],offset=[0,0,0.05]`, and validates it.
pub fn parse(text: &str) -> Result<Strategy, ParseError> {
    let (name, rest) = text.split_once(':').unwrap_or((text, ""));
    let mut table = toml::Table::new();
    table.insert("name".to_owned(), toml::Value::String(name.trim().to_owned()));
    for item in split_items(rest) {
        let (key, value) = item
            .split_once('=')
            .ok_or_else(|| ParseError::NotKeyValue { text: text.to_owned(), item: item.to_owned() })?;
        table.insert(key.trim().to_owned(), parse_value(value));
    }
    let strategy = Strategy::deserialize(toml::Value::Table(table))
        .map_err(|e| ParseError::Invalid { text: text.to_owned(), message: e.message().to_owned() })?;
    strategy.validate().map_err(|error| ParseError::Parameter { text: text.to_owned(), error })?;
    Ok(strategy)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Read from JSON (a job, a spec over the wire), a strategy or an idle detector out
    /// of range is refused while deserialising; in range, it round-trips unchanged.
    #[test]
    fn deserialising_checks_the_ranges() {
        let pip = parse("pip:sigma=0.8").unwrap();
        let json = serde_json::to_string(&pip).unwrap();
        assert_eq!(
            json,
            r#"{"name":"pip","perturbation":"home","sigma":0.8,"steps":10,"cooldown":20,"sites":[],"offset":[0.0,0.0,0.05]}"#
        );
        assert_eq!(serde_json::from_str::<Strategy>(&json).unwrap(), pip);
        let err = serde_json::from_str::<Strategy>(&json.replace("0.8", "1.8")).unwrap_err().to_string();
        assert!(err.starts_with("pip: sigma = 1.8 is invalid: expected 0 <= sigma <= 1"), "{err}");
        let idle = r#"{"measure":"step","chunk":20,"epsilon":0.0,"t":8}"#;
        let err = serde_json::from_str::<IdleConfig>(idle).unwrap_err().to_string();
        assert!(err.starts_with("idle detector: epsilon = 0.0 is invalid"), "{err}");
        // Unchecked reads it as written, for a reader that checks it with more context.
        let Unchecked(raw) = serde_json::from_str::<Unchecked<IdleConfig>>(idle).unwrap();
        assert_eq!(raw.epsilon, 0.0);
    }

    #[test]
    fn names_alone_give_the_paper_defaults() {
        assert_eq!(parse("base").unwrap(), Strategy::Base);
        assert_eq!(
            parse("pip").unwrap(),
            Strategy::Pip {
                perturbation: PerturbationKind::Home,
                sigma: 0.6,
                steps: 10,
                cooldown: 20,
                sites: vec![],
                offset: [0.0, 0.0, 0.05],
            }
        );
        assert_eq!(parse("pause-filtered").unwrap(), Strategy::PauseFiltered { open_loop: 40 });
        for name in NAMES {
            assert_eq!(parse(name).unwrap().name(), name);
        }
    }

    #[test]
    fn parameters_of_every_type() {
        let s = parse("pip:perturbation=retreat,sites=[grip, tip],offset=[0,0,0.1],steps=5").unwrap();
        let Strategy::Pip { perturbation, sites, offset, steps, .. } = s else { panic!("{s:?}") };
        assert_eq!(perturbation, PerturbationKind::Retreat);
        assert_eq!(sites, ["grip", "tip"]);
        assert_eq!(offset, [0.0, 0.0, 0.1]);
        assert_eq!(steps, 5);
        assert_eq!(
            parse("noise:probability=0.5,std=1").unwrap(),
            Strategy::Noise { probability: 0.5, std: 1.0 }
        );
    }

    #[test]
    fn errors_name_the_strategy_the_field_and_the_value() {
        let err = parse("pip:sigma=1.5").unwrap_err().to_string();
        assert_eq!(
            err,
            "strategy `pip:sigma=1.5`: pip: sigma = 1.5 is invalid: expected 0 <= sigma <= 1 (paper: 0.6)"
        );
        let err = parse("pip:sigm=0.5").unwrap_err().to_string();
        assert!(err.contains("unknown field `sigm`") && err.contains("sigma"), "{err}");
        let err = parse("greedy").unwrap_err().to_string();
        assert!(err.contains("unknown variant `greedy`") && err.contains("base, pip, noise, rnd"), "{err}");
        let err = parse("rnd:samples=1").unwrap_err().to_string();
        assert!(err.ends_with("rnd: samples = 1 is invalid: expected 2 to 1024"), "{err}");
        let err = parse("rnd:hidden=4000000000").unwrap_err().to_string();
        assert!(err.ends_with("rnd: hidden = 4000000000 is invalid: expected 1 to 8192"), "{err}");
        assert!(matches!(parse("noise:std").unwrap_err(), ParseError::NotKeyValue { .. }));
        let err = parse("noise:std=high").unwrap_err().to_string();
        assert!(err.contains("invalid type"), "{err}");
    }

    #[test]
    fn specs_read_the_same_tables_from_toml() {
        let table: toml::Table = "name = \"rnd\"\nsamples = 4\n".parse().unwrap();
        let s = Strategy::deserialize(toml::Value::Table(table)).unwrap();
        assert_eq!(s, Strategy::Rnd { samples: 4, hidden: 64, features: 16, lr: 1e-3 });
    }

    #[test]
    fn idle_defaults_are_the_pac_setting() {
        let c = IdleConfig::default();
        assert_eq!(c.measure(), Measure::Chunk { len: 20 });
        assert_eq!((c.epsilon, c.t), (0.06, 8));
        assert!(IdleConfig { epsilon: 0.0, ..c }.validate().is_err());
    }
}
