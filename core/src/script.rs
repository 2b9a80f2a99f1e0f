//! Scripted trajectories: piecewise-linear waypoints, and the human-like pauses that
//! make demonstrations realistic (the paper's demos pause before hard maneuvers).
//!
//! A [`Script`] maps script time (control steps) to a vector of targets. A
//! [`Timeline`] maps episode steps to script time: inside a pause the script clock
//! stops, so the expert holds still (plus jitter) and the episode grows by the pause.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::rng::Rng;

/// At script step `t` the trajectory passes through `values`.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoint {
    pub t: u32,
    pub values: Vec<f64>,
}

/// Why waypoints do not form a script.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ScriptError {
    Empty,
    FirstNotAtZero { t: u32 },
    NotIncreasing { index: usize, t: u32, previous: u32 },
    DimensionMismatch { index: usize, got: usize, expected: usize },
}

impl fmt::Display for ScriptError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ScriptError::Empty => write!(f, "a script needs at least one waypoint"),
            ScriptError::FirstNotAtZero { t } => write!(f, "the first waypoint is at step {t}, not 0"),
            ScriptError::NotIncreasing { index, t, previous } => {
                write!(f, "waypoint {index} is at step {t}, not after the previous one at {previous}")
            }
            ScriptError::DimensionMismatch { index, got, expected } => {
                write!(f, "waypoint {index} has {got} values, the first has {expected}")
            }
        }
    }
}

impl std::error::Error for ScriptError {}

/// Waypoints with strictly increasing times starting at 0, all of one dimension.
#[derive(Debug, Clone, PartialEq)]
pub struct Script {
    waypoints: Vec<Waypoint>,
}

impl Script {
    pub fn new(waypoints: Vec<Waypoint>) -> Result<Script, ScriptError> {
        let first = waypoints.first().ok_or(ScriptError::Empty)?;
        if first.t != 0 {
            return Err(ScriptError::FirstNotAtZero { t: first.t });
        }
        let dim = first.values.len();
        for (index, pair) in waypoints.windows(2).enumerate() {
            if pair[1].t <= pair[0].t {
                return Err(ScriptError::NotIncreasing {
                    index: index + 1,
                    t: pair[1].t,
                    previous: pair[0].t,
                });
            }
        }
        if let Some((index, w)) = waypoints.iter().enumerate().find(|(_, w)| w.values.len() != dim) {
            return Err(ScriptError::DimensionMismatch { index, got: w.values.len(), expected: dim });
        }
        Ok(Script { waypoints })
    }

    /// The time of the last waypoint: the script's length in steps.
    pub fn duration(&self) -> u32 {
        self.waypoints.last().map_or(0, |w| w.t)
    }

    pub fn dim(&self) -> usize {
        self.waypoints[0].values.len()
    }

    /// The targets at script step `t`: linear between the waypoints around it, the
    /// last waypoint's values from its time on.
    pub fn at(&self, t: u32, out: &mut [f64]) {
        let next = self.waypoints.partition_point(|w| w.t <= t);
        if next == self.waypoints.len() {
            out.copy_from_slice(&self.waypoints[next - 1].values);
            return;
        }
        let (a, b) = (&self.waypoints[next - 1], &self.waypoints[next]);
        let frac = f64::from(t - a.t) / f64::from(b.t - a.t);
        for ((o, &x), &y) in out.iter_mut().zip(&a.values).zip(&b.values) {
            *o = x + frac * (y - x);
        }
    }
}

/// Where and how long the expert pauses, and how much it trembles meanwhile. Fields
/// left out (in a spec's `[demos.pauses]`) keep the [`PauseConfig::teleop`] values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PauseConfig {
    /// Off switch: no pauses at all when false.
    pub enabled: bool,
    /// Chance that the expert pauses at each pause site it reaches.
    pub probability: f64,
    /// Pause length in control steps, drawn uniformly from `min_steps..=max_steps`.
    pub min_steps: u32,
    pub max_steps: u32,
    /// Standard deviation of the jitter added to the held targets while paused, in the
    /// targets' units (metres for end-effector positions, joint units otherwise).
    pub jitter: f64,
    /// The sites (as the task's expert names them, e.g. `grasp`, `insertion`, and
    /// `random` for the random ones) where the expert may pause; empty means every site.
    pub sites: Vec<String>,
    /// Operator noise: the standard deviation of white noise added to the position
    /// targets at every step, paused or not (in the targets' units); 0, the default,
    /// is none.
    #[serde(skip_serializing_if = "is_zero")]
    pub noise: f64,
    /// Pause sites at random script times, drawn per demonstration on top of the
    /// task's named ones (`random` in `sites`), each paused at like those: pauses at
    /// states that other demonstrations pass through without stopping, so that a
    /// paused state looks like a moving one. 0, the default, is none.
    #[serde(skip_serializing_if = "is_zero_u32")]
    pub random_sites: u32,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn is_zero_u32(x: &u32) -> bool {
    *x == 0
}

/// The name of the pause sites [`random_sites`] draws.
pub const RANDOM_SITE: &str = "random";

/// `config.random_sites` sites at uniform script times in `1..duration`, from `rng`
/// (none when the script is too short to have an inside).
pub fn random_sites(config: &PauseConfig, duration: u32, rng: &mut Rng) -> Vec<PauseSite> {
    if duration < 2 {
        return Vec::new();
    }
    (0..config.random_sites)
        .map(|_| PauseSite { name: RANDOM_SITE, t: rng.int_inclusive(1, u64::from(duration - 1)) as u32 })
        .collect()
}

/// The operator's hand on the targets of one demonstration: tremor (`jitter`) while
/// paused and operator `noise` at every step, each from its own seeded stream, so
/// that turning one on leaves the other's draws as they were.
#[derive(Debug, Clone)]
pub struct Hand {
    jitter: f64,
    noise: f64,
    jitter_rng: Rng,
    noise_rng: Rng,
}

impl Hand {
    pub fn new(config: &PauseConfig, jitter_rng: Rng, noise_rng: Rng) -> Hand {
        Hand { jitter: config.jitter, noise: config.noise, jitter_rng, noise_rng }
    }

    /// Moves the position targets `xs` of one step as the hand does.
    pub fn apply<'a>(&mut self, paused: bool, xs: impl IntoIterator<Item = &'a mut f64>) {
        for x in xs {
            if paused {
                *x += self.jitter * self.jitter_rng.normal();
            }
            if self.noise > 0.0 {
                *x += self.noise * self.noise_rng.normal();
            }
        }
    }
}

impl PauseConfig {
    /// Teleoperation-like defaults: a pause before most hard maneuvers, 0.3-1.2 s at
    /// 50 Hz, with sub-millimetre tremor.
    pub fn teleop() -> PauseConfig {
        PauseConfig {
            enabled: true,
            probability: 0.7,
            min_steps: 15,
            max_steps: 60,
            jitter: 3e-4,
            sites: Vec::new(),
            noise: 0.0,
            random_sites: 0,
        }
    }

    pub fn off() -> PauseConfig {
        PauseConfig { enabled: false, ..PauseConfig::teleop() }
    }

    /// Range checks, with the field and value named.
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.probability) {
            return Err(format!("probability = {}: expected a chance in [0, 1]", self.probability));
        }
        crate::limits::count("max_steps", self.max_steps.into(), 0, crate::limits::STEPS.into())?;
        if self.min_steps > self.max_steps {
            return Err(format!(
                "min_steps = {} > max_steps = {}: expected min_steps <= max_steps",
                self.min_steps, self.max_steps
            ));
        }
        if !(self.jitter.is_finite() && self.jitter >= 0.0) {
            return Err(format!("jitter = {}: expected a standard deviation >= 0", self.jitter));
        }
        if !(self.noise.is_finite() && self.noise >= 0.0) {
            return Err(format!("noise = {}: expected a standard deviation >= 0", self.noise));
        }
        crate::limits::count("random_sites", self.random_sites.into(), 0, MAX_RANDOM_SITES.into())?;
        Ok(())
    }
}

/// The most random pause sites a demonstration may have.
pub const MAX_RANDOM_SITES: u32 = 100;

impl Default for PauseConfig {
    fn default() -> PauseConfig {
        PauseConfig::teleop()
    }
}

/// A site in a script where an expert may hesitate: just before script step `t`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PauseSite {
    pub name: &'static str,
    pub t: u32,
}

/// One planned pause: the script clock stops at `at` for `steps` episode steps.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pause {
    pub site: &'static str,
    pub at: u32,
    pub steps: u32,
}

/// Draws the pauses of one episode. Each enabled site pauses with the configured
/// probability; draws happen for every site in order, so a seed's plan does not
/// depend on which sites are enabled.
pub fn plan_pauses(config: &PauseConfig, sites: &[PauseSite], rng: &mut Rng) -> Vec<Pause> {
    let mut plan = Vec::new();
    for site in sites {
        let pauses = rng.chance(config.probability);
        let steps = rng.int_inclusive(u64::from(config.min_steps), u64::from(config.max_steps)) as u32;
        let wanted = config.sites.is_empty() || config.sites.iter().any(|s| s == site.name);
        if config.enabled && wanted && pauses && steps > 0 {
            plan.push(Pause { site: site.name, at: site.t, steps });
        }
    }
    plan.sort_by_key(|p| p.at);
    plan
}

/// Maps episode steps to script steps through a pause plan.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Timeline {
    pauses: Vec<Pause>,
}

impl Timeline {
    pub fn new(mut pauses: Vec<Pause>) -> Timeline {
        pauses.sort_by_key(|p| p.at);
        Timeline { pauses }
    }

    /// The script step at episode step `k`, and whether the expert is paused there.
    pub fn script_time(&self, k: u32) -> (u32, bool) {
        let mut shift = 0;
        for pause in &self.pauses {
            let start = pause.at + shift;
            if k < start {
                break;
            }
            if k < start + pause.steps {
                return (pause.at, true);
            }
            shift += pause.steps;
        }
        (k - shift, false)
    }

    /// Episode steps needed to play a script of `duration` steps with these pauses.
    pub fn episode_len(&self, duration: u32) -> u32 {
        duration + self.pauses.iter().filter(|p| p.at <= duration).map(|p| p.steps).sum::<u32>()
    }

    pub fn pauses(&self) -> &[Pause] {
        &self.pauses
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(t: u32, values: &[f64]) -> Waypoint {
        Waypoint { t, values: values.to_vec() }
    }

    #[test]
    fn interpolates_between_waypoints_and_holds_the_last() {
        let script =
            Script::new(vec![wp(0, &[0.0, 10.0]), wp(10, &[1.0, 10.0]), wp(20, &[1.0, 0.0])]).unwrap();
        let mut out = [0.0; 2];
        let mut at = |t| {
            script.at(t, &mut out);
            out
        };
        assert_eq!(at(0), [0.0, 10.0]);
        assert_eq!(at(5), [0.5, 10.0]);
        assert_eq!(at(10), [1.0, 10.0]);
        assert_eq!(at(15), [1.0, 5.0]);
        assert_eq!(at(20), [1.0, 0.0]);
        assert_eq!(at(99), [1.0, 0.0]);
        assert_eq!(script.duration(), 20);
    }

    #[test]
    fn malformed_scripts_are_refused() {
        assert_eq!(Script::new(vec![]), Err(ScriptError::Empty));
        assert_eq!(Script::new(vec![wp(1, &[0.0])]), Err(ScriptError::FirstNotAtZero { t: 1 }));
        assert_eq!(
            Script::new(vec![wp(0, &[0.0]), wp(5, &[1.0]), wp(5, &[2.0])]),
            Err(ScriptError::NotIncreasing { index: 2, t: 5, previous: 5 })
        );
        let err = Script::new(vec![wp(0, &[0.0]), wp(5, &[1.0, 2.0])]).unwrap_err();
        assert_eq!(err.to_string(), "waypoint 1 has 2 values, the first has 1");
    }

    /// Two pauses: 3 steps at script step 2 and 2 steps at script step 5.
    /// Episode steps 0 1 | 2 3 4 | 5 6 7 | 8 9 | 10 map to script 0 1 | 2 2 2 | 2 3 4 | 5 5 | 5.
    #[test]
    fn random_sites_fall_inside_the_script_and_pause_like_named_ones() {
        let config = PauseConfig { random_sites: 50, probability: 1.0, ..PauseConfig::teleop() };
        let sites = random_sites(&config, 10, &mut Rng::new(3));
        assert_eq!(sites.len(), 50);
        assert!(sites.iter().all(|s| s.name == RANDOM_SITE && (1..10).contains(&s.t)));
        // Every time inside is drawn at some point, and the same seed draws the same.
        let times: std::collections::BTreeSet<u32> = sites.iter().map(|s| s.t).collect();
        assert_eq!(times.len(), 9);
        assert_eq!(random_sites(&config, 10, &mut Rng::new(3)), sites);
        assert!(random_sites(&config, 1, &mut Rng::new(3)).is_empty());
        assert!(random_sites(&PauseConfig::teleop(), 300, &mut Rng::new(3)).is_empty());
        // Named out, they do not pause.
        let only_grasp = PauseConfig { sites: vec!["grasp".into()], ..config };
        assert!(plan_pauses(&only_grasp, &sites, &mut Rng::new(1)).is_empty());
        assert_eq!(plan_pauses(&config, &sites, &mut Rng::new(1)).len(), 50);
    }

    #[test]
    fn the_hand_trembles_while_paused_and_adds_noise_everywhere() {
        let mut xs = [0.0; 3];
        // Neither: nothing moves, whatever the streams.
        let still = PauseConfig { jitter: 0.0, ..PauseConfig::teleop() };
        let mut hand = Hand::new(&still, Rng::new(1), Rng::new(2));
        hand.apply(true, &mut xs);
        hand.apply(false, &mut xs);
        assert_eq!(xs, [0.0; 3]);
        // Jitter alone: only paused steps move, by jitter times the jitter stream's draws.
        let mut hand = Hand::new(&PauseConfig::teleop(), Rng::new(1), Rng::new(2));
        hand.apply(false, &mut xs);
        assert_eq!(xs, [0.0; 3]);
        hand.apply(true, &mut xs);
        let mut stream = Rng::new(1);
        let want: Vec<f64> = (0..3).map(|_| 3e-4 * stream.normal()).collect();
        assert_eq!(xs.to_vec(), want);
        // Noise alone: every step, from the noise stream only.
        let noisy = PauseConfig { jitter: 0.0, noise: 0.01, ..PauseConfig::teleop() };
        let mut hand = Hand::new(&noisy, Rng::new(1), Rng::new(2));
        let mut ys = [0.0; 2];
        hand.apply(false, &mut ys);
        let mut stream = Rng::new(2);
        assert_eq!(ys.to_vec(), (0..2).map(|_| 0.01 * stream.normal()).collect::<Vec<_>>());
    }

    #[test]
    fn new_options_keep_the_serialised_defaults_and_are_checked() {
        // Left out, they leave the JSON (and so every spec id and cache key) as it was.
        let json = serde_json::to_string(&PauseConfig::teleop()).unwrap();
        assert!(!json.contains("noise") && !json.contains("random_sites"), "{json}");
        let bad = PauseConfig { noise: -1.0, ..PauseConfig::teleop() };
        assert_eq!(bad.validate().unwrap_err(), "noise = -1: expected a standard deviation >= 0");
        let many = PauseConfig { random_sites: 101, ..PauseConfig::teleop() };
        assert!(many.validate().unwrap_err().contains("random_sites"));
    }

    #[test]
    fn timeline_stops_the_script_clock_inside_pauses() {
        let timeline = Timeline::new(vec![
            Pause { site: "insertion", at: 5, steps: 2 },
            Pause { site: "grasp", at: 2, steps: 3 },
        ]);
        let got: Vec<(u32, bool)> = (0..12).map(|k| timeline.script_time(k)).collect();
        let want = [
            (0, false),
            (1, false),
            (2, true),
            (2, true),
            (2, true),
            (2, false),
            (3, false),
            (4, false),
            (5, true),
            (5, true),
            (5, false),
            (6, false),
        ];
        assert_eq!(got, want);
        assert_eq!(timeline.episode_len(10), 15);
        assert_eq!(Timeline::new(vec![]).script_time(7), (7, false));
    }

    #[test]
    fn pause_plans_follow_the_config() {
        let sites = [PauseSite { name: "grasp", t: 100 }, PauseSite { name: "insertion", t: 300 }];
        let always = PauseConfig { probability: 1.0, min_steps: 10, max_steps: 20, ..PauseConfig::teleop() };
        let plan = plan_pauses(&always, &sites, &mut Rng::new(1));
        assert_eq!(
            plan.iter().map(|p| (p.site, p.at)).collect::<Vec<_>>(),
            [("grasp", 100), ("insertion", 300)]
        );
        assert!(plan.iter().all(|p| (10..=20).contains(&p.steps)), "{plan:?}");

        assert!(plan_pauses(&PauseConfig::off(), &sites, &mut Rng::new(1)).is_empty());
        assert!(
            plan_pauses(&PauseConfig { probability: 0.0, ..always.clone() }, &sites, &mut Rng::new(1))
                .is_empty()
        );

        // Restricting the sites keeps the draws of the others: same seed, same lengths.
        let only_insertion = PauseConfig { sites: vec!["insertion".into()], ..always };
        let restricted = plan_pauses(&only_insertion, &sites, &mut Rng::new(1));
        assert_eq!(restricted, [plan[1].clone()]);
    }

    /// Over many draws the share of sites that pause matches the probability.
    #[test]
    fn pause_probability_is_honoured() {
        let sites = [PauseSite { name: "grasp", t: 10 }];
        let config = PauseConfig { probability: 0.3, ..PauseConfig::teleop() };
        let mut rng = Rng::new(5);
        let n = 20_000;
        let paused = (0..n).filter(|_| !plan_pauses(&config, &sites, &mut rng).is_empty()).count();
        let share = paused as f64 / f64::from(n);
        // Standard error sqrt(0.3 * 0.7 / n) = 0.0032.
        assert!((share - 0.3).abs() < 0.015, "share {share}");
    }
}
