//! Progress of an experiment's pipeline on the terminal: one bar per stage group
//! (demos, training, each round's evaluation, collection and fine-tunes) with its
//! rate and ETA, from the coordinator's status stream. Without a terminal, one line
//! per group as it finishes.

use std::collections::BTreeMap;
use std::time::Instant;

use flywheel_core::schedule::StageState;
use flywheel_core::sequential::Anytime;
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use proto::v1 as pb;

/// What a group of stages (one kind in one round) adds up to.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
struct Tally {
    done: u64,
    total: u64,
    successes: u64,
    /// Every stage of the group is done.
    finished: bool,
    failed: bool,
    /// Why a stage of the group waits for a worker ("waiting for a gpu worker").
    waiting: Option<String>,
}

/// Sums the stages of a status reply by group (kind and round), in pipeline order.
fn groups(status: &pb::StatusReply) -> Vec<(String, Tally)> {
    let mut groups: Vec<(String, Tally)> = Vec::new();
    for stage in &status.stages {
        let name = match stage.kind.as_str() {
            "demos" | "train" => stage.kind.clone(),
            kind => format!("{kind} r{}", stage.round),
        };
        let at = match groups.iter().position(|(n, _)| *n == name) {
            Some(at) => at,
            None => {
                let empty = Tally { finished: true, ..Tally::default() };
                groups.push((name, empty));
                groups.len() - 1
            }
        };
        let t = &mut groups[at].1;
        t.done += stage.done;
        t.total += stage.total;
        t.successes += stage.successes;
        t.finished &=
            [StageState::Done.as_str(), StageState::Stopped.as_str()].contains(&stage.state.as_str());
        t.failed |= stage.state == StageState::Failed.as_str();
        if !stage.waiting.is_empty() && t.waiting.is_none() {
            t.waiting = Some(stage.waiting.clone());
        }
    }
    groups
}

/// One line per group, for `flywheel status`.
pub fn summary(status: &pb::StatusReply) -> String {
    let e = status.experiment.clone().unwrap_or_default();
    let mut out = format!(
        "{} {}: {}/{} episodes, {:.1} episodes/s, {} workers",
        e.name, e.state, e.trials_done, e.trials_total, status.episodes_per_second, status.workers
    );
    for (name, t) in groups(status) {
        out += &format!("\n  {name:<14} {:>6}/{:<6} {}", t.done, t.total, note(&name, &t));
    }
    out += &anytime(status);
    for stage in status.stages.iter().filter(|s| s.state == StageState::Failed.as_str()) {
        out += &format!("\n  failed: {}: {}", stage.name, stage.error);
    }
    if !e.error.is_empty() {
        out += &format!("\n  failed: {}", e.error);
    }
    out
}

/// With anytime stopping, one line per evaluation: its live confidence sequences (the
/// rate, and the difference to the arm it is compared with) and where it stopped.
fn anytime(status: &pb::StatusReply) -> String {
    let mut out = String::new();
    for arm in &status.arms {
        let Ok(a) = serde_json::from_str::<Anytime>(&arm.anytime_json) else { continue };
        if out.is_empty() {
            out += "\n  anytime-valid intervals (they hold at every n, so the rule may stop on them):";
        }
        let versus = match (a.vs_first, a.against.and_then(|b| status.arms.iter().find(|x| x.arm == b))) {
            (Some(i), Some(first)) => {
                // The level the difference holds at on its own (a family's share of the error).
                let level = a.vs_first_confidence.map_or(String::new(), |c| format!(" at {:.2}%", 100.0 * c));
                format!("  vs {} [{:+.1}, {:+.1}]{level}", first.name, 100.0 * i.lo, 100.0 * i.hi)
            }
            _ => String::new(),
        };
        let state =
            if arm.stopped.is_empty() { "running".to_owned() } else { format!("stopped: {}", arm.stopped) };
        out += &format!(
            "\n    {:<18} n = {:<5} rate [{:.1}, {:.1}]{versus}  {state}",
            format!("{} r{}", arm.name, arm.round),
            a.trials,
            100.0 * a.rate.lo,
            100.0 * a.rate.hi
        );
    }
    out
}

fn note(name: &str, t: &Tally) -> String {
    let state = if t.failed {
        "failed"
    } else if t.finished {
        "done"
    } else {
        ""
    };
    let state = match (&t.waiting, state) {
        (Some(waiting), "") => waiting.as_str(),
        (_, state) => state,
    };
    let rollouts = name.starts_with("eval") || name.starts_with("collect");
    match (rollouts && t.done > 0, state) {
        (true, s) => format!("{:.1}% success {s}", 100.0 * t.successes as f64 / t.done as f64),
        (false, s) => s.to_owned(),
    }
}

/// One group's progress as a log line: `eval r0   120/600 27.5% success at 95 s`.
fn line(name: &str, t: &Tally, seconds: f64) -> String {
    format!("{name:<14} {}/{} {} at {seconds:.0} s", t.done, t.total, note(name, t).trim_end())
}

/// Live bars on a terminal; elsewhere (Slurm logs, CI) a line per finished group and,
/// every [`LINE_EVERY`], a line per group under way.
pub struct Bars {
    multi: MultiProgress,
    style: ProgressStyle,
    /// One bar per group, by name; a finished bar is a group already reported.
    bars: BTreeMap<String, ProgressBar>,
    started: Instant,
    tty: bool,
    /// When the last progress lines were printed (without a terminal).
    lines_at: Option<Instant>,
}

/// How often progress lines go to a non-terminal.
pub const LINE_EVERY: std::time::Duration = std::time::Duration::from_secs(30);

/// A rate as the bars show it: one decimal, units per second ("-" before any time).
pub fn rate(per_second: f64) -> String {
    if per_second.is_finite() && per_second > 0.0 { format!("{per_second:.1}/s") } else { "-".to_owned() }
}

impl std::fmt::Debug for Bars {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bars").field("groups", &self.bars.len()).finish()
    }
}

impl Bars {
    pub fn new(tty: bool) -> Bars {
        let target = if tty { ProgressDrawTarget::stderr_with_hz(10) } else { ProgressDrawTarget::hidden() };
        // indicatif's own {per_sec} prints every digit of a rate ("233,292.3775603838/s"
        // for a stage that finished before the watch began).
        let style = ProgressStyle::with_template(
            "{prefix:<14} [{bar:30}] {pos:>6}/{len:<6} {rate:>10} ETA {eta:>4} {msg}",
        )
        .expect("a valid template")
        .with_key("rate", |state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
            let _ = w.write_str(&rate(state.per_sec()));
        })
        .progress_chars("=> ");
        Bars {
            multi: MultiProgress::with_draw_target(target),
            style,
            bars: BTreeMap::new(),
            started: Instant::now(),
            tty,
            lines_at: None,
        }
    }

    pub fn update(&mut self, status: &pb::StatusReply) {
        for (name, t) in groups(status) {
            let bar = self.bars.entry(name.clone()).or_insert_with(|| {
                let bar = self.multi.add(ProgressBar::new(t.total));
                bar.set_style(self.style.clone());
                bar.set_prefix(name.clone());
                bar
            });
            bar.set_length(t.total);
            bar.set_position(t.done);
            bar.set_message(note(&name, &t));
            if (t.finished || t.failed) && !bar.is_finished() {
                bar.finish();
                if !self.tty {
                    eprintln!("{}", line(&name, &t, self.started.elapsed().as_secs_f64()));
                }
            }
        }
        let due = self.lines_at.is_none_or(|at| at.elapsed() >= LINE_EVERY);
        if !self.tty && due {
            self.lines_at = Some(Instant::now());
            let seconds = self.started.elapsed().as_secs_f64();
            for (name, t) in groups(status).iter().filter(|(_, t)| !t.finished && !t.failed) {
                eprintln!("{}", line(name, t, seconds));
            }
        }
    }

    pub fn finish(&self) {
        for bar in self.bars.values() {
            if !bar.is_finished() {
                bar.abandon();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_and_log_lines_are_formatted() {
        assert_eq!(rate(233_292.377_560_383_8), "233292.4/s");
        assert_eq!(rate(0.0), "-");
        assert_eq!(rate(f64::INFINITY), "-");
        let t = Tally { done: 120, total: 600, successes: 33, ..Tally::default() };
        assert_eq!(line("eval r0", &t, 95.2), "eval r0        120/600 27.5% success at 95 s");
        let waiting =
            Tally { total: 1, waiting: Some("waiting for a gpu worker".into()), ..Tally::default() };
        assert_eq!(line("train", &waiting, 3.0), "train          0/1 waiting for a gpu worker at 3 s");
    }

    fn stage(
        kind: &str,
        round: u32,
        state: &str,
        done: u64,
        total: u64,
        successes: u64,
    ) -> pb::StageProgress {
        pb::StageProgress {
            name: format!("{kind} x"),
            state: state.into(),
            done,
            total,
            successes,
            error: String::new(),
            kind: kind.into(),
            round,
            waiting: String::new(),
        }
    }

    #[test]
    fn stages_sum_by_kind_and_round_in_pipeline_order() {
        let status = pb::StatusReply {
            stages: vec![
                stage("demos", 0, "done", 25, 25, 0),
                stage("demos", 0, "running", 5, 25, 0),
                stage("eval", 0, "done", 10, 10, 4),
                stage("collect", 0, "done", 5, 5, 1),
                stage("eval", 0, "running", 2, 10, 1),
                stage("eval", 1, "waiting", 0, 10, 0),
            ],
            ..Default::default()
        };
        let g = groups(&status);
        let names: Vec<&str> = g.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["demos", "eval r0", "collect r0", "eval r1"]);
        assert_eq!((g[0].1.done, g[0].1.total, g[0].1.finished), (30, 50, false));
        assert_eq!((g[1].1.done, g[1].1.successes), (12, 5));
        assert!(g[2].1.finished);
        assert_eq!(note("eval r0", &g[1].1), "41.7% success ");
    }
}
