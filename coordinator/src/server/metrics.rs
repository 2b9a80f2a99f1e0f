//! The coordinator's Prometheus metrics, served as `/metrics` on the `--http` address:
//! counters bumped where their events happen (leases, renewals, expiries, reports,
//! episodes, artifact bytes, the report commit's latency), gauges read from the
//! scheduler at each scrape (workers seen within a lease TTL and their slots, queued
//! jobs per experiment and kind).

use std::time::Duration;

use flywheel_core::episode::EndReason;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// What a report did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(super) enum ReportOutcome {
    /// A new trial, committed.
    Recorded,
    /// A trial already recorded (a retry, a late report of an expired lease).
    Duplicate,
}

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
struct ReportLabels {
    outcome: &'static str,
}

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
struct EpisodeLabels {
    success: &'static str,
    end: &'static str,
}

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
struct DirectionLabels {
    direction: &'static str,
}

#[derive(Debug, Clone, PartialEq, Eq, Hash, EncodeLabelSet)]
struct QueueLabels {
    experiment: String,
    kind: &'static str,
}

/// The metrics of one coordinator (when off, every update returns at once).
#[derive(Debug)]
pub(super) struct Metrics {
    enabled: bool,
    registry: Registry,
    leases: Counter,
    renewals: Counter,
    expiries: Counter,
    reports: Family<ReportLabels, Counter>,
    episodes: Family<EpisodeLabels, Counter>,
    commit_seconds: Histogram,
    artifact_bytes: Family<DirectionLabels, Counter>,
    workers: Gauge,
    slots: Gauge,
    queued: Family<QueueLabels, Gauge>,
}

/// An episode's end reason as a label value.
fn end_label(end: &EndReason) -> &'static str {
    match end {
        EndReason::Success => "success",
        EndReason::MaxSteps => "max_steps",
        EndReason::ScriptEnded => "script_ended",
        EndReason::Unstable(_) => "unstable",
        EndReason::BadAction(_) => "bad_action",
    }
}

impl Metrics {
    pub(super) fn new(enabled: bool) -> Metrics {
        let mut registry = Registry::with_prefix("flywheel");
        let metrics = Metrics {
            enabled,
            leases: Counter::default(),
            renewals: Counter::default(),
            expiries: Counter::default(),
            reports: Family::default(),
            episodes: Family::default(),
            // 100 µs to ~1.6 s: a group commit is a few ms on a quiet disk.
            commit_seconds: Histogram::new(exponential_buckets(1e-4, 2.0, 15)),
            artifact_bytes: Family::default(),
            workers: Gauge::default(),
            slots: Gauge::default(),
            queued: Family::default(),
            registry: Registry::default(),
        };
        registry.register("leases", "Jobs leased to workers", metrics.leases.clone());
        registry.register("lease_renewals", "Leases renewed by heartbeats", metrics.renewals.clone());
        registry.register(
            "lease_expiries",
            "Leases that expired without a heartbeat",
            metrics.expiries.clone(),
        );
        registry.register("reports", "Episode reports, by outcome", metrics.reports.clone());
        registry.register(
            "episodes",
            "Episodes recorded, by success and end reason",
            metrics.episodes.clone(),
        );
        registry.register(
            "report_commit_seconds",
            "Time a recorded report waited for its group commit",
            metrics.commit_seconds.clone(),
        );
        registry.register(
            "artifact_bytes",
            "Artifact bytes uploaded to (in) and fetched from (out) the coordinator",
            metrics.artifact_bytes.clone(),
        );
        registry.register("workers", "Workers heard from within a lease TTL", metrics.workers.clone());
        registry.register(
            "worker_slots",
            "Slots of the workers heard from within a lease TTL",
            metrics.slots.clone(),
        );
        registry.register("queued_jobs", "Queued jobs per experiment and kind", metrics.queued.clone());
        Metrics { registry, ..metrics }
    }

    pub(super) fn leased(&self, jobs: usize) {
        if !self.enabled {
            return;
        }
        self.leases.inc_by(jobs as u64);
    }

    pub(super) fn renewed(&self, leases: usize) {
        if !self.enabled {
            return;
        }
        self.renewals.inc_by(leases as u64);
    }

    pub(super) fn expired(&self, leases: usize) {
        if !self.enabled {
            return;
        }
        self.expiries.inc_by(leases as u64);
    }

    /// A report's outcome; a recorded one with its episode's success and end, and the
    /// time its commit took.
    pub(super) fn reported(&self, outcome: ReportOutcome, episode: Option<(bool, &EndReason, Duration)>) {
        if !self.enabled {
            return;
        }
        let outcome = match outcome {
            ReportOutcome::Recorded => "recorded",
            ReportOutcome::Duplicate => "duplicate",
        };
        self.reports.get_or_create(&ReportLabels { outcome }).inc();
        if let Some((success, end, commit)) = episode {
            let success = if success { "true" } else { "false" };
            self.episodes.get_or_create(&EpisodeLabels { success, end: end_label(end) }).inc();
            self.commit_seconds.observe(commit.as_secs_f64());
        }
    }

    pub(super) fn artifact_in(&self, bytes: u64) {
        if !self.enabled {
            return;
        }
        self.artifact_bytes.get_or_create(&DirectionLabels { direction: "in" }).inc_by(bytes);
    }

    pub(super) fn artifact_out(&self, bytes: u64) {
        if !self.enabled {
            return;
        }
        self.artifact_bytes.get_or_create(&DirectionLabels { direction: "out" }).inc_by(bytes);
    }

    /// The text exposition, with the queue as `queued` gives it ((short experiment id,
    /// job kind) per queued job) and the live workers' slots (one entry per worker).
    pub(super) fn render(&self, queued: &[(String, &'static str)], live_slots: &[u32]) -> String {
        self.workers.set(live_slots.len() as i64);
        self.slots.set(live_slots.iter().map(|s| i64::from(*s)).sum());
        self.queued.clear();
        for (experiment, kind) in queued {
            self.queued.get_or_create(&QueueLabels { experiment: experiment.clone(), kind }).inc();
        }
        let mut out = String::new();
        encode(&mut out, &self.registry).expect("writing to a String does not fail");
        out
    }
}

/// The classic Prometheus text format (0.0.4) of an OpenMetrics exposition, for
/// scrapers and tools that do not ask for OpenMetrics (`promtool check metrics`, older
/// Prometheus): a counter family is named with its samples' `_total` suffix, and the
/// `# EOF` and `# UNIT` lines go.
pub(super) fn classic(openmetrics: &str) -> String {
    let counters: std::collections::HashSet<&str> =
        openmetrics.lines().filter_map(|l| l.strip_prefix("# TYPE ")?.strip_suffix(" counter")).collect();
    let mut out = String::with_capacity(openmetrics.len());
    for line in openmetrics.lines() {
        if line == "# EOF" || line.starts_with("# UNIT ") {
            continue;
        }
        let renamed = ["# HELP ", "# TYPE "].iter().find_map(|p| {
            let rest = line.strip_prefix(p)?;
            let (name, tail) = rest.split_once(' ')?;
            counters.contains(name).then(|| format!("{p}{name}_total {tail}"))
        });
        out += renamed.as_deref().unwrap_or(line);
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_classic_format_names_counters_with_total() {
        let open = "# HELP a_leases Jobs.\n# TYPE a_leases counter\na_leases_total 3\n\
                    # HELP a_workers Seen.\n# TYPE a_workers gauge\na_workers 1\n# EOF\n";
        assert_eq!(
            classic(open),
            "# HELP a_leases_total Jobs.\n# TYPE a_leases_total counter\na_leases_total 3\n\
             # HELP a_workers Seen.\n# TYPE a_workers gauge\na_workers 1\n"
        );
    }

    /// The exposition by hand: counters with `_total`, labels, the gauges from the
    /// scrape's inputs.
    #[test]
    fn counts_and_gauges_render_in_the_text_format() {
        let m = Metrics::new(true);
        m.leased(3);
        m.renewed(2);
        m.reported(ReportOutcome::Recorded, Some((true, &EndReason::Success, Duration::from_millis(3))));
        m.reported(ReportOutcome::Duplicate, None);
        m.artifact_in(10);
        let text = m.render(&[("abc".into(), "rollout"), ("abc".into(), "rollout")], &[2]);
        for line in [
            "flywheel_leases_total 3",
            "flywheel_lease_renewals_total 2",
            "flywheel_reports_total{outcome=\"recorded\"} 1",
            "flywheel_reports_total{outcome=\"duplicate\"} 1",
            "flywheel_episodes_total{success=\"true\",end=\"success\"} 1",
            "flywheel_report_commit_seconds_count 1",
            "flywheel_artifact_bytes_total{direction=\"in\"} 10",
            "flywheel_workers 1",
            "flywheel_worker_slots 2",
            "flywheel_queued_jobs{experiment=\"abc\",kind=\"rollout\"} 2",
        ] {
            assert!(text.lines().any(|l| l == line), "{line:?} not in:\n{text}");
        }
        let later = m.render(&[], &[]);
        assert!(!later.contains("flywheel_queued_jobs{"), "{later}");
        let off = Metrics::new(false);
        off.leased(3);
        assert!(off.render(&[], &[]).lines().any(|l| l == "flywheel_leases_total 0"));
    }
}
