//! Progress of an experiment's pipeline on the terminal: one bar per stage group
//! (demos, training, each round's evaluation, collection and fine-tunes) with its
//! rate and ETA, from the coordinator's status stream. Without a terminal, one line
//! per group as it finishes.

use std::collections::BTreeMap;
use std::time::Instant;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use proto::v1 as pb;

/// A group of stages: their kind and round, in pipeline order.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Group {
    order: usize,
    name: String,
}

/// What a group adds up to.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Tally {
    done: u64,
    total: u64,
    successes: u64,
    finished: bool,
    failed: bool,
}

/// Sums the stages of a status reply by group (kind and round).
fn groups(status: &pb::StatusReply) -> BTreeMap<Group, Tally> {
    let mut order: Vec<String> = Vec::new();
    let mut tallies: BTreeMap<String, Tally> = BTreeMap::new();
    let mut finished: BTreeMap<String, bool> = BTreeMap::new();
    for stage in &status.stages {
        let name = match stage.kind.as_str() {
            "demos" | "train" => stage.kind.clone(),
            kind => format!("{kind} r{}", stage.round),
        };
        if !order.contains(&name) {
            order.push(name.clone());
        }
        let t = tallies.entry(name.clone()).or_default();
        t.done += stage.done;
        t.total += stage.total;
        t.successes += stage.successes;
        t.failed |= stage.state == "failed";
        let all_done = finished.entry(name).or_insert(true);
        *all_done &= stage.state == "done";
    }
    tallies
        .into_iter()
        .map(|(name, mut t)| {
            t.finished = finished[&name];
            let order = order.iter().position(|n| n == &name).unwrap_or(usize::MAX);
            (Group { order, name }, t)
        })
        .collect()
}

/// One line per group, for `flywheel status`.
pub fn summary(status: &pb::StatusReply) -> String {
    let e = status.experiment.clone().unwrap_or_default();
    let mut out = format!(
        "{} {}: {}/{} episodes, {:.1} episodes/s, {} workers",
        e.name, e.state, e.trials_done, e.trials_total, status.episodes_per_second, status.workers
    );
    for (group, t) in groups(status) {
        out += &format!("\n  {:<14} {:>6}/{:<6} {}", group.name, t.done, t.total, note(&group.name, &t));
    }
    for stage in status.stages.iter().filter(|s| s.state == "failed") {
        out += &format!("\n  failed: {}: {}", stage.name, stage.error);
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
    bars: BTreeMap<Group, ProgressBar>,
    reported: BTreeMap<Group, bool>,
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
        Bars {
            multi: MultiProgress::with_draw_target(target),
            bars: BTreeMap::new(),
            reported: BTreeMap::new(),
            started: Instant::now(),
            tty,
        }
    }

    pub fn update(&mut self, status: &pb::StatusReply) {
        let style = ProgressStyle::with_template(
            "{prefix:<14} [{bar:30}] {pos:>6}/{len:<6} {per_sec:>10} ETA {eta:>4} {msg}",
        )
        .expect("a valid template")
        .progress_chars("=> ");
        for (group, t) in groups(status) {
            let bar = self.bars.entry(group.clone()).or_insert_with(|| {
                let bar = self.multi.add(ProgressBar::new(t.total));
                bar.set_style(style.clone());
                bar.set_prefix(group.name.clone());
                bar
            });
            bar.set_length(t.total);
            bar.set_position(t.done);
            bar.set_message(note(&group.name, &t));
            let ended = t.finished || t.failed;
            if ended && !self.reported.get(&group).copied().unwrap_or(false) {
                self.reported.insert(group.clone(), true);
                bar.finish();
                if !self.tty {
                    eprintln!(
                        "{:<14} {}/{} {} at {:.0} s",
                        group.name,
                        t.done,
                        t.total,
                        note(&group.name, &t),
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
        let g: Vec<(String, Tally)> = groups(&status).into_iter().map(|(g, t)| (g.name, t)).collect();
        let names: Vec<&str> = g.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["demos", "eval r0", "collect r0", "eval r1"]);
        assert_eq!((g[0].1.done, g[0].1.total, g[0].1.finished), (30, 50, false));
        assert_eq!((g[1].1.done, g[1].1.successes), (12, 5));
        assert!(g[2].1.finished);
        assert_eq!(note("eval r0", &g[1].1), "41.7% success ");
    }
}
