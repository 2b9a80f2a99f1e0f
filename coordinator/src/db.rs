//! The SQLite database: opening, migrating, and the queries on it.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Row, SqlitePool};

use flywheel_core::episode::EndReason;
use flywheel_core::metrics::{EpisodeMetrics, Mean};
use flywheel_core::results;
use flywheel_core::schedule::{Capabilities, ExperimentState, JobStatus};

use crate::{Error, Result};

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// The most episode rows in one INSERT: 25 columns each, far below SQLite's 32,766
/// variables a statement.
const EPISODE_CHUNK: usize = 256;

/// A handle to the database; cheap to clone.
#[derive(Debug, Clone)]
pub struct Db {
    pool: SqlitePool,
    path: PathBuf,
}

/// One row of the `events` log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Event {
    pub at_unix_ms: i64,
    pub kind: String,
    pub detail: String,
}

/// One row of the `workers` table: a worker as it registered.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkerRow {
    pub id: String,
    pub name: String,
    pub capabilities: Capabilities,
    /// `flywheel X mujoco Y libtorch Z`.
    pub versions: String,
}

impl Db {
    /// Opens the database at `path`, creating it and its parent directory if missing,
    /// in WAL mode, and applies every pending migration.
    pub async fn open(path: &Path) -> Result<Db> {
        let open_err = |source| Error::Open { path: path.to_path_buf(), source };
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|err| open_err(sqlx::Error::Io(err)))?;
        }
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(5));
        let pool =
            SqlitePoolOptions::new().max_connections(4).connect_with(options).await.map_err(open_err)?;
        MIGRATOR.run(&pool).await.map_err(|source| Error::Migrate { path: path.to_path_buf(), source })?;
        Ok(Db { pool, path: path.to_path_buf() })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends an event to the log, stamped with the current wall-clock time.
    pub async fn record_event(&self, kind: &str, detail: &str) -> Result<()> {
        sqlx::query("INSERT INTO events (at_unix_ms, kind, detail) VALUES (?, ?, ?)")
            .bind(now_unix_ms())
            .bind(kind)
            .bind(detail)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// The event log, oldest first.
    pub async fn events(&self) -> Result<Vec<Event>> {
        let mut events = self.events_matching("", usize::MAX).await?;
        events.reverse();
        Ok(events)
    }

    /// The newest `limit` events whose detail starts with `prefix` (an experiment's
    /// id), newest first.
    pub async fn events_matching(&self, prefix: &str, limit: usize) -> Result<Vec<Event>> {
        let pattern: String = prefix
            .chars()
            .flat_map(|c| if matches!(c, '%' | '_' | '\\') { vec!['\\', c] } else { vec![c] })
            .chain(['%'])
            .collect();
        let rows = sqlx::query(
            "SELECT at_unix_ms, kind, detail FROM events WHERE detail LIKE ? ESCAPE '\\' ORDER BY id DESC LIMIT ?",
        )
        .bind(pattern)
        .bind(i64::try_from(limit).unwrap_or(i64::MAX))
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                Ok(Event { at_unix_ms: row.try_get(0)?, kind: row.try_get(1)?, detail: row.try_get(2)? })
            })
            .collect()
    }

    /// Waits for pending writes and closes every connection.
    pub async fn close(self) {
        self.pool.close().await;
    }
}

/// Milliseconds since the Unix epoch, now.
pub fn now_unix_ms() -> i64 {
    let now = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
    i64::try_from(now.as_millis()).unwrap_or(i64::MAX)
}

/// An experiment row.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentRow {
    pub id: String,
    pub seq: i64,
    pub name: String,
    pub spec_json: String,
    pub state: ExperimentState,
    pub created_unix_ms: i64,
    pub finished_unix_ms: Option<i64>,
    /// Why it failed, when no job's error says it (see [`Db::fail_experiment`]).
    pub error: Option<String>,
}

/// An arm row.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmRow {
    pub arm: u32,
    pub name: String,
    pub strategy_json: String,
    pub policy_artifact: String,
}

/// A job row as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    pub id: u64,
    pub experiment_id: String,
    pub seq: i64,
    pub arm: u32,
    pub round: u32,
    pub trial_start: u32,
    pub trial_end: u32,
    pub state: JobStatus,
    pub attempt: u32,
    pub last_error: Option<String>,
    pub kind: String,
    pub payload_json: Option<String>,
    pub output_artifact: Option<String>,
    /// The last worker that leased it (`None` for a stage whose output was cached, or
    /// a rollout job that copied another's episodes).
    pub worker_id: Option<String>,
    /// The job (of another experiment, or of another round) whose episodes this rollout
    /// job copied.
    pub reused_from: Option<u64>,
}

/// A job to insert.
#[derive(Debug, Clone, PartialEq)]
pub struct NewJob {
    pub kind: &'static str,
    pub arm: u32,
    pub round: u32,
    pub trials: std::ops::Range<u32>,
    pub payload_json: String,
    /// An output already known (a cached stage): the job is stored done.
    pub output: Option<(String, String)>,
    /// A done rollout job with the same payload and trials ([`Db::reusable_rollout`]):
    /// its episodes are copied, and the job is stored done.
    pub reuse: Option<u64>,
}

/// A job as inserted: its id, and the (trial, success) of the episodes it copied.
#[derive(Debug, Clone, PartialEq)]
pub struct Inserted {
    pub id: u64,
    pub copied: Vec<(u32, bool)>,
}

impl ArmRow {
    /// The arm as the result tables name it.
    pub fn into_arm(self) -> results::Arm {
        // Stored by the coordinator from a Strategy; a row that is not JSON shows as is.
        let strategy = serde_json::from_str(&self.strategy_json)
            .unwrap_or(serde_json::Value::String(self.strategy_json));
        results::Arm { arm: self.arm, name: self.name, strategy }
    }
}

/// One recorded trial.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRow {
    pub experiment_id: String,
    pub arm: u32,
    pub round: u32,
    pub trial: u32,
    pub metrics: EpisodeMetrics,
    pub job_id: u64,
    pub attempt: u32,
    pub worker_id: String,
    pub wall_ms: u64,
    pub episode_artifact: Option<String>,
}

impl EpisodeRow {
    /// The trial as the result tables count it.
    pub fn into_trial(self) -> results::Trial {
        results::Trial {
            arm: self.arm,
            round: self.round,
            trial: self.trial,
            metrics: self.metrics,
            wall_ms: self.wall_ms,
        }
    }

    /// The trial as episode listings show it, with its kept episode.
    pub fn into_ref(mut self) -> results::EpisodeRef {
        let artifact = self.episode_artifact.take();
        results::EpisodeRef::of(&self.into_trial(), artifact)
    }
}

/// Recorded trials of an (arm, round), evaluation or collection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrialCounts {
    pub arm: u32,
    pub round: u32,
    pub collect: bool,
    pub done: u64,
    pub successes: u64,
}

/// An experiment's episode counts ([`Db::episode_totals`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeTotals {
    pub episodes: u64,
    /// Copied from an identical job (`jobs.reused_from`).
    pub reused: u64,
    /// The wall time of those it made itself, summed.
    pub wall_ms: u64,
}

/// A job state change to store.
#[derive(Debug, Clone, PartialEq)]
pub struct JobUpdate {
    pub job: u64,
    pub state: JobStatus,
    pub attempt: u32,
    pub worker_id: Option<String>,
    pub last_error: Option<String>,
    /// A completed job's output artifact and report.
    pub output: Option<(String, String)>,
}

fn end_reason_text(end: &EndReason) -> String {
    serde_json::to_string(end).unwrap_or_else(|_| "\"unknown\"".to_owned())
}

impl Db {
    /// The next experiment sequence number.
    pub async fn next_experiment_seq(&self) -> Result<i64> {
        let max: Option<i64> =
            sqlx::query_scalar("SELECT MAX(seq) FROM experiments").fetch_one(&self.pool).await?;
        Ok(max.unwrap_or(0) + 1)
    }

    pub async fn experiment(&self, id: &str) -> Result<Option<ExperimentRow>> {
        let row = sqlx::query(
            "SELECT id, seq, name, spec_json, state, created_unix_ms, finished_unix_ms, error FROM experiments WHERE id = ?",
        )
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| experiment_row(&r)).transpose()
    }

    pub async fn experiments(&self) -> Result<Vec<ExperimentRow>> {
        let rows = sqlx::query(
            "SELECT id, seq, name, spec_json, state, created_unix_ms, finished_unix_ms, error FROM experiments ORDER BY seq",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(experiment_row).collect()
    }

    /// Inserts an experiment with its arms in one transaction.
    pub async fn insert_experiment(&self, experiment: &ExperimentRow, arms: &[ArmRow]) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        sqlx::query(
            "INSERT INTO experiments (id, seq, name, spec_json, state, created_unix_ms) VALUES (?, ?, ?, ?, ?, ?)",
        )
        .bind(&experiment.id)
        .bind(experiment.seq)
        .bind(&experiment.name)
        .bind(&experiment.spec_json)
        .bind(experiment.state.as_str())
        .bind(experiment.created_unix_ms)
        .execute(&mut *tx)
        .await?;
        for arm in arms {
            sqlx::query(
                "INSERT INTO arms (experiment_id, arm, name, strategy_json, policy_artifact) VALUES (?, ?, ?, ?, ?)",
            )
            .bind(&experiment.id)
            .bind(arm.arm)
            .bind(&arm.name)
            .bind(&arm.strategy_json)
            .bind(&arm.policy_artifact)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Inserts jobs of an experiment in one transaction, with the episodes of those
    /// that reuse another's; returns them in order.
    pub async fn insert_jobs(&self, experiment_id: &str, jobs: &[NewJob]) -> Result<Vec<Inserted>> {
        let now = now_unix_ms();
        let mut tx = self.pool.begin().await?;
        let mut inserted = Vec::with_capacity(jobs.len());
        for job in jobs {
            let (output, report) = job.output.clone().unzip();
            let done = output.is_some() || job.reuse.is_some();
            let id: i64 = sqlx::query_scalar(
                "INSERT INTO jobs (experiment_id, arm, round, trial_start, trial_end, state, kind, payload_json, \
                 output_artifact, report_json, reused_from) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
            )
            .bind(experiment_id)
            .bind(job.arm)
            .bind(job.round)
            .bind(job.trials.start)
            .bind(job.trials.end)
            .bind(if done { JobStatus::Done } else { JobStatus::Queued }.as_str())
            .bind(job.kind)
            .bind(&job.payload_json)
            .bind(output)
            .bind(report)
            .bind(job.reuse.map(|j| j as i64))
            .fetch_one(&mut *tx)
            .await?;
            let mut copied = Vec::new();
            if let Some(source) = job.reuse {
                // The source's episodes under this experiment's arm, round and job; the
                // worker, attempt and wall time stay the ones that made them.
                let rows = sqlx::query(
                    "INSERT OR IGNORE INTO episodes (experiment_id, arm, round, trial, seed, success, steps, \
                     max_reward, end_reason, idle_segments, idle_steps, first_idle, perturbations, \
                     perturbed_steps, variance_idle_sum, variance_idle_n, variance_active_sum, variance_active_n, \
                     job_id, attempt, worker_id, wall_ms, episode_artifact, recorded_unix_ms, \
                     variance_by_coordinate) \
                     SELECT ?, ?, ?, e.trial, e.seed, e.success, e.steps, e.max_reward, e.end_reason, \
                     e.idle_segments, e.idle_steps, e.first_idle, e.perturbations, e.perturbed_steps, \
                     e.variance_idle_sum, e.variance_idle_n, e.variance_active_sum, e.variance_active_n, ?, \
                     e.attempt, e.worker_id, e.wall_ms, e.episode_artifact, ?, e.variance_by_coordinate \
                     FROM episodes e JOIN jobs s ON s.id = ? WHERE e.experiment_id = s.experiment_id \
                     AND e.arm = s.arm AND e.round = s.round AND e.trial >= s.trial_start AND e.trial < s.trial_end \
                     RETURNING trial, success",
                )
                .bind(experiment_id)
                .bind(job.arm)
                .bind(job.round)
                .bind(id)
                .bind(now)
                .bind(source as i64)
                .fetch_all(&mut *tx)
                .await?;
                copied = rows.iter().map(|r| Ok((r.try_get(0)?, r.try_get(1)?))).collect::<Result<_>>()?;
                // RETURNING gives no order.
                copied.sort_unstable();
            }
            inserted.push(Inserted { id: id as u64, copied });
        }
        tx.commit().await?;
        Ok(inserted)
    }

    /// A done rollout job with this payload and these trials, every one of them
    /// recorded, of another experiment or of another (arm, round) of this one (a round
    /// whose fine-tune kept its parent evaluates the same policy again): the first
    /// such, by id. Its episodes are this job's, since an episode depends on the
    /// payload and the trial alone.
    pub async fn reusable_rollout(
        &self,
        (experiment_id, arm, round): (&str, u32, u32),
        payload_json: &str,
        trials: std::ops::Range<u32>,
    ) -> Result<Option<u64>> {
        let id: Option<i64> = sqlx::query_scalar(
            "SELECT s.id FROM jobs s WHERE s.kind = 'rollout' AND s.state = 'done' AND s.trial_start = ? \
             AND s.trial_end = ? AND NOT (s.experiment_id = ? AND s.arm = ? AND s.round = ?) \
             AND s.payload_json = ? \
             AND (SELECT COUNT(*) FROM episodes e WHERE e.experiment_id = s.experiment_id AND e.arm = s.arm \
             AND e.round = s.round AND e.trial >= s.trial_start AND e.trial < s.trial_end) \
             = s.trial_end - s.trial_start \
             ORDER BY s.id LIMIT 1",
        )
        .bind(trials.start)
        .bind(trials.end)
        .bind(experiment_id)
        .bind(arm)
        .bind(round)
        .bind(payload_json)
        .fetch_optional(&self.pool)
        .await?;
        Ok(id.map(|id| id as u64))
    }

    /// A cached stage output (artifact, report) by its input key.
    pub async fn stage_output(&self, key: &str) -> Result<Option<(String, String)>> {
        let row =
            sqlx::query("SELECT output_artifact, COALESCE(report_json, '') FROM stage_outputs WHERE key = ?")
                .bind(key)
                .fetch_optional(&self.pool)
                .await?;
        row.map(|r| Ok((r.try_get(0)?, r.try_get(1)?))).transpose()
    }

    /// Remembers a stage's output under its input key (the first one stays).
    pub async fn put_stage_output(&self, key: &str, kind: &str, artifact: &str, report: &str) -> Result<()> {
        sqlx::query(
            "INSERT OR IGNORE INTO stage_outputs (key, kind, output_artifact, report_json, created_unix_ms) \
             VALUES (?, ?, ?, ?, ?)",
        )
        .bind(key)
        .bind(kind)
        .bind(artifact)
        .bind(report)
        .bind(now_unix_ms())
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// The artifacts of the recorded episodes of (arm, round) in `trials`, by trial.
    pub async fn episode_artifacts(
        &self,
        experiment_id: &str,
        arm: u32,
        round: u32,
        trials: std::ops::Range<u32>,
    ) -> Result<Vec<Option<String>>> {
        let rows = sqlx::query(
            "SELECT episode_artifact FROM episodes WHERE experiment_id = ? AND arm = ? AND round = ? \
             AND trial >= ? AND trial < ? ORDER BY trial",
        )
        .bind(experiment_id)
        .bind(arm)
        .bind(round)
        .bind(trials.start)
        .bind(trials.end)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(|r| Ok(r.try_get(0)?)).collect()
    }

    pub async fn arms(&self, experiment_id: &str) -> Result<Vec<ArmRow>> {
        let rows = sqlx::query(
            "SELECT arm, name, strategy_json, policy_artifact FROM arms WHERE experiment_id = ? ORDER BY arm",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(ArmRow {
                    arm: r.try_get(0)?,
                    name: r.try_get(1)?,
                    strategy_json: r.try_get(2)?,
                    policy_artifact: r.try_get(3)?,
                })
            })
            .collect()
    }

    /// Every job of the running experiments, with their experiment's sequence number.
    pub async fn running_jobs(&self) -> Result<Vec<JobRow>> {
        self.jobs_of(None).await
    }

    /// Every job of one experiment.
    pub async fn jobs(&self, experiment_id: &str) -> Result<Vec<JobRow>> {
        self.jobs_of(Some(experiment_id)).await
    }

    /// The jobs of one experiment, or of every running one.
    async fn jobs_of(&self, experiment_id: Option<&str>) -> Result<Vec<JobRow>> {
        macro_rules! select {
            ($condition:literal) => {
                concat!(
                    "SELECT j.id, j.experiment_id, e.seq, j.arm, j.round, j.trial_start, j.trial_end, j.state, ",
                    "j.attempt, j.last_error, j.kind, j.payload_json, j.output_artifact, j.worker_id, j.reused_from ",
                    "FROM jobs j JOIN experiments e ON e.id = j.experiment_id WHERE ",
                    $condition,
                    " ORDER BY j.id"
                )
            };
        }
        let rows = match experiment_id {
            Some(id) => sqlx::query(select!("e.id = ?")).bind(id).fetch_all(&self.pool).await?,
            None => sqlx::query(select!("e.state = 'running'")).fetch_all(&self.pool).await?,
        };
        rows.iter()
            .map(|r| {
                Ok(JobRow {
                    id: r.try_get::<i64, _>(0)? as u64,
                    experiment_id: r.try_get(1)?,
                    seq: r.try_get(2)?,
                    arm: r.try_get(3)?,
                    round: r.try_get(4)?,
                    trial_start: r.try_get(5)?,
                    trial_end: r.try_get(6)?,
                    state: named(r, 7)?,
                    attempt: r.try_get(8)?,
                    last_error: r.try_get(9)?,
                    kind: r.try_get(10)?,
                    payload_json: r.try_get(11)?,
                    output_artifact: r.try_get(12)?,
                    worker_id: r.try_get(13)?,
                    reused_from: r.try_get::<Option<i64>, _>(14)?.map(|j| j as u64),
                })
            })
            .collect()
    }

    /// Every experiment's round-0 rollout policies (artifact hashes or served ids), as
    /// (experiment id, policy): what a search over specs shares.
    pub async fn round0_policies(&self) -> Result<Vec<(String, String)>> {
        let rows = sqlx::query(
            "SELECT DISTINCT experiment_id, json_extract(payload_json, '$.policy') FROM jobs \
             WHERE kind = 'rollout' AND round = 0 AND payload_json IS NOT NULL",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .filter_map(|r| match (r.try_get(0), r.try_get::<Option<String>, _>(1)) {
                (Ok(e), Ok(Some(p))) => Some(Ok((e, p))),
                (Err(e), _) | (_, Err(e)) => Some(Err(e.into())),
                _ => None,
            })
            .collect()
    }

    /// The recorded trials of an experiment: (arm, round, trial, success).
    pub async fn recorded_trials(&self, experiment_id: &str) -> Result<Vec<(u32, u32, u32, bool)>> {
        let rows = sqlx::query("SELECT arm, round, trial, success FROM episodes WHERE experiment_id = ?")
            .bind(experiment_id)
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(|r| Ok((r.try_get(0)?, r.try_get(1)?, r.try_get(2)?, r.try_get(3)?))).collect()
    }

    /// Writes episodes (ignoring trials already recorded) and job updates in one
    /// transaction: the group commit of the report path.
    pub async fn write_batch(&self, episodes: &[EpisodeRow], jobs: &[JobUpdate]) -> Result<()> {
        let now = now_unix_ms();
        let mut tx = self.pool.begin().await?;
        // Multi-row inserts, in chunks of powers of two (256, 128, ..., 1 rows): at most
        // nine statement texts, each prepared once per connection and reused.
        let mut rest = episodes;
        while !rest.is_empty() {
            let n = EPISODE_CHUNK.min(1 << rest.len().ilog2());
            let (chunk, tail) = rest.split_at(n);
            let mut insert = sqlx::QueryBuilder::<sqlx::Sqlite>::new(
                "INSERT OR IGNORE INTO episodes (experiment_id, arm, round, trial, seed, success, steps, max_reward, \
                 end_reason, idle_segments, idle_steps, first_idle, perturbations, perturbed_steps, \
                 variance_idle_sum, variance_idle_n, variance_active_sum, variance_active_n, job_id, attempt, \
                 worker_id, wall_ms, episode_artifact, recorded_unix_ms, variance_by_coordinate) ",
            );
            insert.push_values(chunk, |mut row, e| {
                let m = &e.metrics;
                row.push_bind(&e.experiment_id)
                    .push_bind(e.arm)
                    .push_bind(e.round)
                    .push_bind(e.trial)
                    .push_bind(m.seed as i64)
                    .push_bind(m.success)
                    .push_bind(m.steps)
                    .push_bind(m.max_reward)
                    .push_bind(end_reason_text(&m.end))
                    .push_bind(m.idle_segments)
                    .push_bind(m.idle_steps)
                    .push_bind(m.first_idle)
                    .push_bind(m.perturbations)
                    .push_bind(m.perturbed_steps)
                    .push_bind(m.variance_idle.sum)
                    .push_bind(m.variance_idle.n as i64)
                    .push_bind(m.variance_active.sum)
                    .push_bind(m.variance_active.n as i64)
                    .push_bind(e.job_id as i64)
                    .push_bind(e.attempt)
                    .push_bind(&e.worker_id)
                    .push_bind(e.wall_ms as i64)
                    .push_bind(&e.episode_artifact)
                    .push_bind(now)
                    .push_bind(
                        (!m.by_coordinate.is_empty())
                            .then(|| serde_json::to_string(&m.by_coordinate).expect("means serialise")),
                    );
            });
            insert.build().persistent(true).execute(&mut *tx).await?;
            rest = tail;
        }
        for j in jobs {
            sqlx::query("UPDATE jobs SET state = ?, attempt = ?, worker_id = COALESCE(?, worker_id), last_error = ? WHERE id = ?")
                .bind(j.state.as_str())
                .bind(j.attempt)
                .bind(&j.worker_id)
                .bind(&j.last_error)
                .bind(j.job as i64)
                .execute(&mut *tx)
                .await?;
            if let Some((artifact, report)) = &j.output {
                sqlx::query("UPDATE jobs SET output_artifact = ?, report_json = ? WHERE id = ?")
                    .bind(artifact)
                    .bind(report)
                    .bind(j.job as i64)
                    .execute(&mut *tx)
                    .await?;
            }
        }
        tx.commit().await?;
        Ok(())
    }

    /// A finished job's output artifact and report, if it has one.
    pub async fn job_output(&self, job: u64) -> Result<Option<(String, String)>> {
        let row = sqlx::query(
            "SELECT output_artifact, report_json FROM jobs WHERE id = ? AND output_artifact IS NOT NULL",
        )
        .bind(job as i64)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| Ok((r.try_get(0)?, r.try_get(1)?))).transpose()
    }

    /// Every recorded episode of an experiment, ordered by arm, round, trial.
    pub async fn episodes(&self, experiment_id: &str) -> Result<Vec<EpisodeRow>> {
        let rows = sqlx::query(
            "SELECT arm, round, trial, seed, success, steps, max_reward, end_reason, idle_segments, idle_steps, \
             first_idle, perturbations, perturbed_steps, variance_idle_sum, variance_idle_n, variance_active_sum, \
             variance_active_n, job_id, attempt, worker_id, wall_ms, episode_artifact, variance_by_coordinate \
             FROM episodes WHERE experiment_id = ? ORDER BY arm, round, trial",
        )
        .bind(experiment_id)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                let end: String = r.try_get(7)?;
                let metrics = EpisodeMetrics {
                    seed: r.try_get::<i64, _>(3)? as u64,
                    success: r.try_get(4)?,
                    steps: r.try_get(5)?,
                    max_reward: r.try_get(6)?,
                    end: serde_json::from_str(&end).unwrap_or(EndReason::MaxSteps),
                    idle_segments: r.try_get(8)?,
                    idle_steps: r.try_get(9)?,
                    first_idle: r.try_get(10)?,
                    perturbations: r.try_get(11)?,
                    perturbed_steps: r.try_get(12)?,
                    variance_idle: Mean { sum: r.try_get(13)?, n: r.try_get::<i64, _>(14)? as u64 },
                    variance_active: Mean { sum: r.try_get(15)?, n: r.try_get::<i64, _>(16)? as u64 },
                    by_coordinate: r
                        .try_get::<Option<String>, _>(22)?
                        .and_then(|j| serde_json::from_str(&j).ok())
                        .unwrap_or_default(),
                };
                Ok(EpisodeRow {
                    experiment_id: experiment_id.to_owned(),
                    arm: r.try_get(0)?,
                    round: r.try_get(1)?,
                    trial: r.try_get(2)?,
                    metrics,
                    job_id: r.try_get::<i64, _>(17)? as u64,
                    attempt: r.try_get(18)?,
                    worker_id: r.try_get(19)?,
                    wall_ms: r.try_get::<i64, _>(20)? as u64,
                    episode_artifact: r.try_get(21)?,
                })
            })
            .collect()
    }

    /// Recorded trials and successes per (arm, round, trial >= `split`): evaluation and
    /// collection counted apart.
    pub async fn progress(&self, experiment_id: &str, split: u32) -> Result<Vec<TrialCounts>> {
        let rows = sqlx::query(
            "SELECT arm, round, trial >= ?, COUNT(*), SUM(success) FROM episodes WHERE experiment_id = ? \
             GROUP BY arm, round, trial >= ?",
        )
        .bind(split)
        .bind(experiment_id)
        .bind(split)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(TrialCounts {
                    arm: r.try_get(0)?,
                    round: r.try_get(1)?,
                    collect: r.try_get(2)?,
                    done: r.try_get::<i64, _>(3)? as u64,
                    successes: r.try_get::<i64, _>(4)? as u64,
                })
            })
            .collect()
    }

    /// When the experiment's first episode was recorded.
    pub async fn first_episode_unix_ms(&self, experiment_id: &str) -> Result<Option<i64>> {
        Ok(sqlx::query_scalar("SELECT MIN(recorded_unix_ms) FROM episodes WHERE experiment_id = ?")
            .bind(experiment_id)
            .fetch_one(&self.pool)
            .await?)
    }

    /// An experiment's recorded episodes, those of them copied from identical jobs, and
    /// the wall time the others took, summed.
    pub async fn episode_totals(&self, experiment_id: &str) -> Result<EpisodeTotals> {
        let (episodes, reused, wall): (i64, i64, i64) = sqlx::query_as(
            "SELECT COUNT(*), COALESCE(SUM(j.reused_from IS NOT NULL), 0), \
             COALESCE(SUM(CASE WHEN j.reused_from IS NULL THEN e.wall_ms ELSE 0 END), 0) \
             FROM episodes e LEFT JOIN jobs j ON j.id = e.job_id WHERE e.experiment_id = ?",
        )
        .bind(experiment_id)
        .fetch_one(&self.pool)
        .await?;
        Ok(EpisodeTotals {
            episodes: episodes.max(0) as u64,
            reused: reused.max(0) as u64,
            wall_ms: wall.max(0) as u64,
        })
    }

    pub async fn set_experiment_state(&self, id: &str, state: ExperimentState) -> Result<()> {
        self.end_experiment(id, state, None).await
    }

    /// Ends an experiment as failed with `reason`: one the coordinator cannot run.
    pub async fn fail_experiment(&self, id: &str, reason: &str) -> Result<()> {
        self.end_experiment(id, ExperimentState::Failed, Some(reason)).await
    }

    /// Sets an experiment's state and end time, and its error when one is given.
    async fn end_experiment(&self, id: &str, state: ExperimentState, error: Option<&str>) -> Result<()> {
        sqlx::query(
            "UPDATE experiments SET state = ?, finished_unix_ms = ?, error = COALESCE(?, error) WHERE id = ?",
        )
        .bind(state.as_str())
        .bind(now_unix_ms())
        .bind(error)
        .bind(id)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Records a worker that registered (again, with the same id: only when it was
    /// last seen changes).
    pub async fn upsert_worker(&self, worker: &WorkerRow) -> Result<()> {
        let now = now_unix_ms();
        let caps = &worker.capabilities;
        sqlx::query(
            "INSERT INTO workers (id, name, slots, can_train, has_gpu, versions, registered_unix_ms, last_seen_unix_ms, \
             cores, cuda_devices, free_memory_bytes) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) \
             ON CONFLICT (id) DO UPDATE SET last_seen_unix_ms = excluded.last_seen_unix_ms",
        )
        .bind(&worker.id)
        .bind(&worker.name)
        .bind(caps.slots)
        .bind(caps.can_train)
        .bind(caps.cuda_devices > 0)
        .bind(&worker.versions)
        .bind(now)
        .bind(now)
        .bind(caps.cores)
        .bind(caps.cuda_devices)
        .bind(i64::try_from(caps.free_memory_bytes).unwrap_or(i64::MAX))
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    /// Every worker that ever registered, in registration order.
    pub async fn workers(&self) -> Result<Vec<WorkerRow>> {
        let rows = sqlx::query(
            "SELECT id, name, slots, can_train, cores, cuda_devices, free_memory_bytes, versions \
             FROM workers ORDER BY registered_unix_ms, id",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(WorkerRow {
                    id: r.try_get(0)?,
                    name: r.try_get(1)?,
                    capabilities: Capabilities {
                        slots: r.try_get(2)?,
                        can_train: r.try_get(3)?,
                        cores: r.try_get(4)?,
                        cuda_devices: r.try_get(5)?,
                        free_memory_bytes: r.try_get::<i64, _>(6)?.max(0) as u64,
                    },
                    versions: r.try_get(7)?,
                })
            })
            .collect()
    }

    pub async fn insert_artifact(&self, hash: &str, size: u64) -> Result<()> {
        sqlx::query("INSERT OR IGNORE INTO artifacts (hash, size, created_unix_ms) VALUES (?, ?, ?)")
            .bind(hash)
            .bind(size as i64)
            .bind(now_unix_ms())
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Size of the database file and its WAL, in bytes.
    pub fn size_bytes(&self) -> u64 {
        let wal = self.path.with_extension("db-wal");
        [self.path.as_path(), wal.as_path()]
            .iter()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum()
    }
}

/// A state stored by name (see `flywheel_core::schedule`); an unknown name is a
/// decoding error of its column.
fn named<T: std::str::FromStr<Err = String>>(r: &sqlx::sqlite::SqliteRow, index: usize) -> Result<T> {
    let text: String = r.try_get(index)?;
    text.parse().map_err(|e: String| {
        Error::from(sqlx::Error::ColumnDecode { index: index.to_string(), source: e.into() })
    })
}

fn experiment_row(r: &sqlx::sqlite::SqliteRow) -> Result<ExperimentRow> {
    Ok(ExperimentRow {
        id: r.try_get(0)?,
        seq: r.try_get(1)?,
        name: r.try_get(2)?,
        spec_json: r.try_get(3)?,
        state: named(r, 4)?,
        created_unix_ms: r.try_get(5)?,
        finished_unix_ms: r.try_get(6)?,
        error: r.try_get(7)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh file is created with its parent directory, migrated, written and read
    /// back, and reopening it keeps what was written.
    #[tokio::test]
    async fn open_migrate_write_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nested").join("flywheel.db");
        let db = Db::open(&path).await.unwrap();
        db.record_event("started", "first").await.unwrap();
        db.record_event("stopped", "second").await.unwrap();
        db.close().await;

        let db = Db::open(&path).await.unwrap();
        let events = db.events().await.unwrap();
        let kinds: Vec<_> = events.iter().map(|e| (e.kind.as_str(), e.detail.as_str())).collect();
        assert_eq!(kinds, [("started", "first"), ("stopped", "second")]);
        assert!(events[0].at_unix_ms > 1_600_000_000_000, "timestamp {}", events[0].at_unix_ms);
        let mode: String = sqlx::query_scalar("PRAGMA journal_mode").fetch_one(&db.pool).await.unwrap();
        assert_eq!(mode, "wal");
    }

    /// A group commit of 301 episodes (inserted as chunks of 256, 32, 8, 4 and 1 rows)
    /// records each once; sent again with two new ones, it records only those, and a
    /// duplicate keeps the row first written.
    #[tokio::test]
    async fn multi_row_inserts_record_each_episode_once() {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::open(&dir.path().join("flywheel.db")).await.unwrap();
        let experiment = ExperimentRow {
            id: "e".into(),
            seq: 1,
            name: "e".into(),
            spec_json: "{}".into(),
            state: ExperimentState::Running,
            created_unix_ms: 0,
            finished_unix_ms: None,
            error: None,
        };
        db.insert_experiment(&experiment, &[]).await.unwrap();
        let row = |trial: u32, worker: &str| EpisodeRow {
            experiment_id: "e".into(),
            arm: trial % 2,
            round: 0,
            trial,
            metrics: EpisodeMetrics::outcome(u64::from(trial), trial.is_multiple_of(3), trial),
            job_id: 1,
            attempt: 0,
            worker_id: worker.into(),
            wall_ms: 1,
            episode_artifact: None,
        };
        let first: Vec<EpisodeRow> = (0..301).map(|t| row(t, "first")).collect();
        db.write_batch(&first, &[]).await.unwrap();
        let again: Vec<EpisodeRow> = (0..303).map(|t| row(t, "again")).collect();
        db.write_batch(&again, &[]).await.unwrap();
        let got = db.episodes("e").await.unwrap();
        assert_eq!(got.len(), 303);
        let mut keys: Vec<(u32, u32)> = got.iter().map(|e| (e.arm, e.trial)).collect();
        keys.sort_unstable();
        keys.dedup();
        assert_eq!(keys.len(), 303, "no trial twice");
        assert!(got.iter().all(|e| e.metrics.steps == e.trial && e.metrics.seed == u64::from(e.trial)));
        let mut again_rows =
            got.iter().filter(|e| e.worker_id == "again").map(|e| e.trial).collect::<Vec<_>>();
        again_rows.sort_unstable();
        assert_eq!(again_rows, vec![301, 302]);
    }

    /// A path that cannot be a database names the path in the error.
    #[tokio::test]
    async fn unopenable_path_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let err = Db::open(dir.path()).await.unwrap_err().to_string();
        assert!(err.starts_with(&format!("{}: cannot open the database", dir.path().display())), "{err}");
    }
}
