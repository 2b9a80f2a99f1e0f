//! Progress of an experiment's pipeline on the terminal: one bar per stage group
//! (demos, training, each round's evaluation, collection and fine-tunes) with its
//! rate and ETA, from the coordinator's status stream. Without a terminal, one line
//! per group as it finishes.

use std::collections::BTreeMap;
use std::time::Instant;

use flywheel_core::schedule::StageState;
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use proto::v1 as pb;

/// What a group of stages (one kind in one round) adds up to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Tally {
    done: u64,
    total: u64,
    successes: u64,
    /// Every stage of the group is done.
    finished: bool,
    failed: bool,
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
                let empty = Tally { done: 0, total: 0, successes: 0, finished: true, failed: false };
                groups.push((name, empty));
                groups.len() - 1
            }
        };
        let t = &mut groups[at].1;
        t.done += stage.done;
        t.total += stage.total;
        t.successes += stage.successes;
        t.finished &= stage.state == StageState::Done.as_str();
        t.failed |= stage.state == StageState::Failed.as_str();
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
    for stage in status.stages.iter().filter(|s| s.state == StageState::Failed.as_str()) {
        out += &format!("\n  failed: {}: {}", stage.name, stage.error);
    }
    if !e.error.is_empty() {
        out += &format!("\n  failed: {}", e.error);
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
    let rollouts = name.starts_with("eval") || name.starts_with("collect");
    match (rollouts && t.done > 0, state) {
        (true, s) => format!("{:.1}% success {s}", 100.0 * t.successes as f64 / t.done as f64),
        (false, s) => s.to_owned(),
    }
}

/// Live bars (or, without a terminal, a line per finished group).
pub struct Bars {
    multi: MultiProgress,
    style: ProgressStyle,
    /// One bar per group, by name; a finished bar is a group already reported.
    bars: BTreeMap<String, ProgressBar>,
    started: Instant,
    tty: bool,
}

impl std::fmt::Debug for Bars {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bars").field("groups", &self.bars.len()).finish()
    }
}

impl Bars {
    pub fn new(tty: bool) -> Bars {
        let target = if tty { ProgressDrawTarget::stderr_with_hz(10) } else { ProgressDrawTarget::hidden() };
        let style = ProgressStyle::with_template(
            "{prefix:<14} [{bar:30}] {pos:>6}/{len:<6} {per_sec:>10} ETA {eta:>4} {msg}",
        )
        .expect("a valid template")
        .progress_chars("=> ");
        Bars {
            multi: MultiProgress::with_draw_target(target),
            style,
            bars: BTreeMap::new(),
            started: Instant::now(),
            tty,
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
                    eprintln!(
                        "{name:<14} {}/{} {} at {:.0} s",
                        t.done,
                        t.total,
                        note(&name, &t),
                        self.started.elapsed().as_secs_f64()
                    );
                }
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
