//! The coordinator's scheduling decisions, as a pure state machine over jobs: which
//! job a worker gets, when a lease expires, what a report or a release does. Time is
//! an argument (milliseconds), so every case is testable without a clock.
//!
//! A job is a batch of trials of one arm in one round. Jobs move queued -> leased ->
//! done | failed; a lease lives `ttl` after the last heartbeat; an expired or failed
//! lease puts the job back with attempt + 1, and after `max_attempts` the job fails
//! with the last reason. Accounting is per trial and exactly once: a trial already
//! recorded is a duplicate whoever reports it, so late reports from expired leases
//! never double count (execution is at least once).
//!
//! Jobs are handed out in the order of their [`Order`] key (round, phase, first trial,
//! arm), so the trials of all arms interleave and partial results stay balanced.
//!
//! Placement: a job says which workers may run it ([`Need`]): rollouts and
//! demonstrations run on any worker, trainings and fine-tunes where the spec's
//! `[placement] train` ([`Placement`]) sends them. A lease hands a worker the first
//! queued jobs it [`fits`], skipping the others, which wait for a worker that fits
//! them; [`Scheduler::waiting`] says when none of the live workers (those heard from
//! within a lease TTL) does, and for what kind of worker it waits.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use serde::{Deserialize, Serialize};

/// Where a job stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum JobState {
    Queued,
    Leased {
        worker: String,
        expires_ms: u64,
    },
    Done,
    Failed {
        reason: String,
    },
    Cancelled,
    /// Not needed any more: the stopping rule stopped its arm before its first trial.
    /// It ended without failing; reports of its trials still count as recorded.
    Skipped,
}

impl JobState {
    /// The state without its details: what the database stores.
    pub fn status(&self) -> JobStatus {
        match self {
            JobState::Queued => JobStatus::Queued,
            JobState::Leased { .. } => JobStatus::Leased,
            JobState::Done => JobStatus::Done,
            JobState::Failed { .. } => JobStatus::Failed,
            JobState::Cancelled => JobStatus::Cancelled,
            JobState::Skipped => JobStatus::Skipped,
        }
    }

    /// Done, or skipped: ended with nothing left to do and nothing failed.
    pub fn finished(&self) -> bool {
        matches!(self, JobState::Done | JobState::Skipped)
    }
}

/// Declares a state enum whose variants are stored and shown by name: `as_str`,
/// `Display` and `FromStr` (an unknown name is an error naming it and the known ones).
macro_rules! named_states {
    ($(#[$meta:meta])* $name:ident { $($variant:ident => $text:literal),+ $(,)? }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name {
            $($variant),+
        }

        impl $name {
            /// Every state, in declaration order.
            pub const ALL: &[$name] = &[$($name::$variant),+];

            /// The name stored in the database and shown in status.
            pub fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text),+
                }
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl std::str::FromStr for $name {
            type Err = String;

            fn from_str(text: &str) -> Result<$name, String> {
                $name::ALL.iter().copied().find(|s| s.as_str() == text).ok_or_else(|| {
                    let known: Vec<&str> = $name::ALL.iter().map(|s| s.as_str()).collect();
                    format!(
                        concat!(stringify!($name), " {:?} is unknown: expected one of {}"),
                        text,
                        known.join(", ")
                    )
                })
            }
        }
    };
}

named_states! {
    /// A job's state as stored: [`JobState`] without the lease holder or the reason.
    JobStatus {
        Queued => "queued",
        Leased => "leased",
        Done => "done",
        Failed => "failed",
        Cancelled => "cancelled",
        Skipped => "skipped",
    }
}

named_states! {
    /// Where a pipeline stage stands, from the states of its jobs (see [`StageState::of`]).
    StageState {
        Waiting => "waiting",
        Queued => "queued",
        Running => "running",
        Done => "done",
        Failed => "failed",
        Cancelled => "cancelled",
        Stopped => "stopped",
    }
}

impl StageState {
    /// A stage with no jobs yet waits; one failed job fails it, then one cancelled job
    /// cancels it; all done is done, and all done or skipped with one skipped is
    /// stopped (by the stopping rule); one leased job runs it; otherwise it is queued.
    pub fn of(jobs: &[JobStatus]) -> StageState {
        let any = |s: JobStatus| jobs.contains(&s);
        if jobs.is_empty() {
            StageState::Waiting
        } else if any(JobStatus::Failed) {
            StageState::Failed
        } else if any(JobStatus::Cancelled) {
            StageState::Cancelled
        } else if jobs.iter().all(|&s| s == JobStatus::Done) {
            StageState::Done
        } else if jobs.iter().all(|&s| matches!(s, JobStatus::Done | JobStatus::Skipped)) {
            StageState::Stopped
        } else if any(JobStatus::Leased) {
            StageState::Running
        } else {
            StageState::Queued
        }
    }
}

named_states! {
    /// Where an experiment stands: running until every stage is done (done), a job
    /// failed past its attempts (failed), or an admin cancelled it (cancelled).
    ExperimentState { Running => "running", Done => "done", Failed => "failed", Cancelled => "cancelled" }
}

/// The hand-out order: experiment (submission order), round, phase (the pipeline
/// stage's place in its round), first trial, arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Order {
    pub experiment: u64,
    pub round: u32,
    pub phase: u8,
    pub trial_start: u32,
    pub arm: u32,
}

/// Where a spec's trainings and fine-tunes run (`[placement] train`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Placement {
    /// On a GPU worker while one is live, else on any worker that trains.
    #[default]
    Any,
    /// Only on a worker with a CUDA device: waits while none is live.
    Gpu,
    /// Only on a worker without one (keeping the GPUs for other work).
    Cpu,
}

/// What a worker offers, as it registered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Capabilities {
    /// Jobs it runs at once.
    pub slots: u32,
    /// CPU cores it has.
    pub cores: u32,
    /// CUDA devices, as its libtorch sees them.
    pub cuda_devices: u32,
    /// Memory free when it registered.
    pub free_memory_bytes: u64,
    /// Whether it takes trainings and fine-tunes at all.
    pub can_train: bool,
}

impl Capabilities {
    /// A worker that said nothing of itself (no capabilities at Register, or never
    /// registered with this coordinator): taken as one that trains on the CPU.
    pub const UNDECLARED: Capabilities =
        Capabilities { slots: 0, cores: 0, cuda_devices: 0, free_memory_bytes: 0, can_train: true };

    fn has_gpu(&self) -> bool {
        self.cuda_devices > 0
    }

    /// The memory available at registration, in GiB.
    pub fn memory_gib(&self) -> f64 {
        self.free_memory_bytes as f64 / f64::from(1u32 << 30)
    }

    /// A worker that trains on a GPU.
    fn trains_on_gpu(&self) -> bool {
        self.can_train && self.has_gpu()
    }
}

/// `2 slots, 2 cores, 0 CUDA devices, 22.7 GiB available` (`, rollouts only`).
impl std::fmt::Display for Capabilities {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} slots, {} cores, {} CUDA devices, {:.1} GiB available{}",
            self.slots,
            self.cores,
            self.cuda_devices,
            self.memory_gib(),
            if self.can_train { "" } else { ", rollouts only" }
        )
    }
}

/// Which workers may run a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Need {
    /// Rollouts and demonstrations: every worker.
    #[default]
    Any,
    /// A training or a fine-tune, placed as the spec says.
    Train(Placement),
}

/// Whether `worker` may run a job that needs `need`, given whether some live worker
/// trains on a GPU (which `Placement::Any` then prefers).
pub fn fits(need: Need, worker: &Capabilities, gpu_trainer_live: bool) -> bool {
    match need {
        Need::Any => true,
        Need::Train(placement) => {
            worker.can_train
                && match placement {
                    Placement::Any => worker.has_gpu() || !gpu_trainer_live,
                    Placement::Gpu => worker.has_gpu(),
                    Placement::Cpu => !worker.has_gpu(),
                }
        }
    }
}

/// What kind of worker a job waits for when no live worker fits it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Wait {
    /// No worker is live.
    Worker,
    /// Live workers, none of which trains.
    Trainer,
    Gpu,
    Cpu,
}

impl std::fmt::Display for Wait {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Wait::Worker => "waiting for a worker",
            Wait::Trainer => "waiting for a worker that trains",
            Wait::Gpu => "waiting for a gpu worker",
            Wait::Cpu => "waiting for a cpu worker",
        })
    }
}

/// Why none of `live` may run a job that needs `need`; `None` when one may.
pub fn wait_for(need: Need, live: &[Capabilities]) -> Option<Wait> {
    let gpu_trainer_live = live.iter().any(Capabilities::trains_on_gpu);
    if live.iter().any(|w| fits(need, w, gpu_trainer_live)) {
        return None;
    }
    Some(match need {
        _ if live.is_empty() => Wait::Worker,
        Need::Any => Wait::Worker,
        Need::Train(_) if !live.iter().any(|w| w.can_train) => Wait::Trainer,
        Need::Train(Placement::Cpu) => Wait::Cpu,
        Need::Train(_) => Wait::Gpu,
    })
}

/// A registered worker: what it offers, and when it was last heard from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Registered {
    pub capabilities: Capabilities,
    pub heard_ms: u64,
    /// False for a worker restored from the database at start-up and not heard from
    /// since: `heard_ms` is then the start-up, a lease TTL of grace.
    pub heard: bool,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    pub id: u64,
    pub experiment: String,
    pub order: Order,
    /// Which workers may run it.
    pub need: Need,
    /// Trials `[trial_start, trial_end)`.
    pub trial_end: u32,
    pub attempt: u32,
    pub state: JobState,
    /// Trials already recorded.
    pub recorded: BTreeSet<u32>,
}

impl Job {
    pub fn trials(&self) -> std::ops::Range<u32> {
        self.order.trial_start..self.trial_end
    }

    /// Trials still to run.
    pub fn pending(&self) -> Vec<u32> {
        self.trials().filter(|t| !self.recorded.contains(t)).collect()
    }

    fn complete(&self) -> bool {
        self.recorded.len() as u32 == self.trial_end - self.order.trial_start
    }
}

/// A lease handed to a worker.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grant {
    pub job: u64,
    pub attempt: u32,
    /// Trials of the job still to run (recorded ones are skipped).
    pub pending: Vec<u32>,
}

/// What a report did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Recorded {
    /// New trial: count it. `job_done` when it was the job's last.
    New { job_done: bool },
    /// Already recorded (a retry, or a late report of an expired lease): ignore.
    Duplicate,
    /// No such job, or a trial outside it: refuse.
    Unknown,
}

/// A state change the coordinator must persist.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Change {
    pub job: u64,
    pub attempt: u32,
    pub state: JobState,
}

/// Scheduling parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Policy {
    pub lease_ttl_ms: u64,
    pub max_attempts: u32,
}

impl Default for Policy {
    fn default() -> Policy {
        Policy { lease_ttl_ms: 30_000, max_attempts: 3 }
    }
}

/// All jobs the coordinator knows, and the queue.
#[derive(Debug, Clone, Default)]
pub struct Scheduler {
    policy: Policy,
    jobs: HashMap<u64, Job>,
    queue: BTreeMap<Order, u64>,
    /// Leased job ids per worker: every job in the leased state, and only those (lease
    /// adds; retry, record, cancel remove), so that expiry looks at these alone.
    leases: HashMap<String, BTreeSet<u64>>,
    /// Per experiment: jobs not yet ended (queued or leased) and jobs failed.
    open: HashMap<String, (usize, usize)>,
    /// Registered workers by id (live while heard from within a lease TTL).
    workers: BTreeMap<String, Registered>,
}

/// How far an experiment's jobs are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Some job is queued or leased.
    Running,
    /// Every job ended, none failed.
    Done,
    /// Every job ended, at least one failed.
    Failed,
}

impl Scheduler {
    pub fn new(policy: Policy) -> Scheduler {
        Scheduler { policy, ..Scheduler::default() }
    }

    pub fn policy(&self) -> Policy {
        self.policy
    }

    /// Adds a job (new, or loaded from the database: a job loaded as leased is queued
    /// again, since its lease did not survive the restart).
    pub fn insert(&mut self, mut job: Job) {
        if matches!(job.state, JobState::Leased { .. }) {
            job.state = JobState::Queued;
        }
        if job.state == JobState::Queued && job.complete() {
            job.state = JobState::Done;
        }
        let counts = self.open.entry(job.experiment.clone()).or_default();
        match job.state {
            JobState::Queued => {
                counts.0 += 1;
                self.queue.insert(job.order, job.id);
            }
            JobState::Failed { .. } => counts.1 += 1,
            _ => {}
        }
        self.jobs.insert(job.id, job);
    }

    /// Whether every job of `experiment` has ended, in O(1).
    pub fn progress(&self, experiment: &str) -> Progress {
        match self.open.get(experiment) {
            Some((open, _)) if *open > 0 => Progress::Running,
            Some((_, failed)) if *failed > 0 => Progress::Failed,
            _ => Progress::Done,
        }
    }

    /// One of `experiment`'s jobs ended (`failed` or not).
    fn ended(&mut self, experiment: &str, failed: bool) {
        if let Some(counts) = self.open.get_mut(experiment) {
            counts.0 = counts.0.saturating_sub(1);
            counts.1 += usize::from(failed);
        }
    }

    pub fn job(&self, id: u64) -> Option<&Job> {
        self.jobs.get(&id)
    }

    pub fn jobs(&self) -> impl Iterator<Item = &Job> {
        self.jobs.values()
    }

    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    /// A worker registered (or registered again) with `capabilities`.
    pub fn register(&mut self, worker: &str, capabilities: Capabilities, now_ms: u64) {
        self.workers.insert(worker.to_owned(), Registered { capabilities, heard_ms: now_ms, heard: true });
    }

    /// A worker that registered with an earlier coordinator on this database, at this
    /// one's start-up (`now_ms`): workers keep their ids across a restart and lease on
    /// without registering again. It counts as live for one lease TTL, as its leases
    /// would have, so that a GPU worker's trainings, queued again at the restart, wait
    /// for its first heartbeat instead of going to the first CPU worker that polls.
    pub fn restore(&mut self, worker: &str, capabilities: Capabilities, now_ms: u64) {
        self.workers.entry(worker.to_owned()).or_insert(Registered {
            capabilities,
            heard_ms: now_ms,
            heard: false,
        });
    }

    /// Whether `worker` registered with this coordinator or with an earlier one on its
    /// database (restored at start-up).
    pub fn is_registered(&self, worker: &str) -> bool {
        self.workers.contains_key(worker)
    }

    /// A registered worker was heard from (a lease or a heartbeat).
    pub fn heard(&mut self, worker: &str, now_ms: u64) {
        if let Some(w) = self.workers.get_mut(worker) {
            w.heard_ms = w.heard_ms.max(now_ms);
            w.heard = true;
        }
    }

    /// Whether a worker last heard from at `heard_ms` is live at `now_ms`.
    pub fn is_live(&self, heard_ms: u64, now_ms: u64) -> bool {
        heard_ms + self.policy.lease_ttl_ms > now_ms
    }

    /// The workers heard from within a lease TTL of `now_ms`, by id.
    pub fn live_workers(&self, now_ms: u64) -> impl Iterator<Item = (&str, &Registered)> {
        self.workers
            .iter()
            .filter(move |(_, w)| self.is_live(w.heard_ms, now_ms))
            .map(|(id, w)| (id.as_str(), w))
    }

    /// Every registered worker, live or not, by id.
    pub fn workers(&self) -> impl Iterator<Item = (&str, &Registered)> {
        self.workers.iter().map(|(id, w)| (id.as_str(), w))
    }

    /// Why job `id`, queued, waits: no live worker fits it. `None` when one does, or
    /// when the job is not queued.
    pub fn waiting(&self, id: u64, now_ms: u64) -> Option<Wait> {
        self.waits([id], now_ms).remove(&id)
    }

    /// [`Scheduler::waiting`] for each of `ids` that waits, looking at the live workers
    /// once and deciding once per kind of need (a status reply asks for every job).
    pub fn waits(&self, ids: impl IntoIterator<Item = u64>, now_ms: u64) -> HashMap<u64, Wait> {
        let live: Vec<Capabilities> = self.live_workers(now_ms).map(|(_, w)| w.capabilities).collect();
        let mut decided: HashMap<Need, Option<Wait>> = HashMap::new();
        ids.into_iter()
            .filter_map(|id| {
                let job = self.jobs.get(&id).filter(|j| j.state == JobState::Queued)?;
                let wait = *decided.entry(job.need).or_insert_with(|| wait_for(job.need, &live));
                Some((id, wait?))
            })
            .collect()
    }

    /// Leases to `worker` up to `max` of the queued jobs it [`fits`], in order (an
    /// unregistered worker as [`Capabilities::UNDECLARED`]).
    pub fn lease(&mut self, worker: &str, max: usize, now_ms: u64) -> (Vec<Grant>, Vec<Change>) {
        self.heard(worker, now_ms);
        let caps = self.workers.get(worker).map_or(Capabilities::UNDECLARED, |w| w.capabilities);
        // Whether a GPU trainer is live matters to trainings placed on any worker only:
        // looked at once, the first time one is in the way, so that a lease of rollouts
        // costs nothing per registered worker.
        let gpu_trainer_live = std::cell::OnceCell::new();
        let gpu_trainer_live = || {
            *gpu_trainer_live
                .get_or_init(|| self.live_workers(now_ms).any(|(_, w)| w.capabilities.trains_on_gpu()))
        };
        // Only trainings are ever skipped, and there are few of them: the scan stops
        // after `max` fits.
        let picked: Vec<(Order, u64)> = self
            .queue
            .iter()
            .filter(|(_, id)| match self.jobs[id].need {
                Need::Any => true,
                need => fits(need, &caps, gpu_trainer_live()),
            })
            .take(max)
            .map(|(order, id)| (*order, *id))
            .collect();
        let mut grants = Vec::new();
        let mut changes = Vec::new();
        for (order, id) in picked {
            self.queue.remove(&order);
            let job = self.jobs.get_mut(&id).expect("queued jobs exist");
            job.state =
                JobState::Leased { worker: worker.to_owned(), expires_ms: now_ms + self.policy.lease_ttl_ms };
            self.leases.entry(worker.to_owned()).or_default().insert(id);
            grants.push(Grant { job: id, attempt: job.attempt, pending: job.pending() });
            changes.push(Change { job: id, attempt: job.attempt, state: job.state.clone() });
        }
        (grants, changes)
    }

    /// Renews the leases `worker` still holds (job, attempt); returns the ones it
    /// holds but must drop (expired, given to someone else, cancelled, done).
    pub fn heartbeat(&mut self, worker: &str, held: &[(u64, u32)], now_ms: u64) -> Vec<(u64, u32)> {
        self.heard(worker, now_ms);
        let mut revoked = Vec::new();
        for &(id, attempt) in held {
            match self.jobs.get_mut(&id) {
                Some(job)
                    if job.attempt == attempt
                        && matches!(&job.state, JobState::Leased { worker: w, .. } if w == worker) =>
                {
                    job.state = JobState::Leased {
                        worker: worker.to_owned(),
                        expires_ms: now_ms + self.policy.lease_ttl_ms,
                    };
                }
                _ => revoked.push((id, attempt)),
            }
        }
        revoked
    }

    /// Expires every lease whose deadline has passed.
    pub fn expire(&mut self, now_ms: u64) -> Vec<Change> {
        // Only leased jobs can expire: look at those (every lease call expires first).
        let expired: Vec<u64> = self
            .leases
            .values()
            .flatten()
            .filter(|id| {
                self.jobs.get(id).is_some_and(
                    |j| matches!(j.state, JobState::Leased { expires_ms, .. } if expires_ms <= now_ms),
                )
            })
            .copied()
            .collect();
        let mut changes = Vec::new();
        for id in expired {
            changes.push(self.retry(id, "lease expired (no heartbeat)".to_owned(), true));
        }
        changes.sort_by_key(|c| c.job);
        changes
    }

    /// Puts a leased job back: attempt + 1 when `counts`, failed past max attempts.
    fn retry(&mut self, id: u64, reason: String, counts: bool) -> Change {
        let job = self.jobs.get_mut(&id).expect("job exists");
        if let JobState::Leased { worker, .. } = &job.state
            && let Some(set) = self.leases.get_mut(worker)
        {
            set.remove(&id);
        }
        if counts {
            job.attempt += 1;
        }
        let failed = job.attempt >= self.policy.max_attempts;
        if failed {
            job.state = JobState::Failed { reason };
        } else {
            job.state = JobState::Queued;
            self.queue.insert(job.order, id);
        }
        let change = Change { job: id, attempt: job.attempt, state: job.state.clone() };
        if failed {
            let experiment = job.experiment.clone();
            self.ended(&experiment, true);
        }
        change
    }

    /// What [`Scheduler::record`] would do, changing nothing: the coordinator commits a
    /// trial (and the job's end, when it is the last) first, and records it here only
    /// once the commit succeeded, so that a failed write leaves the trial pending.
    pub fn check(&self, id: u64, trial: u32) -> (Recorded, Option<Change>) {
        let Some(job) = self.jobs.get(&id) else { return (Recorded::Unknown, None) };
        if !job.trials().contains(&trial) {
            return (Recorded::Unknown, None);
        }
        if job.recorded.contains(&trial) {
            return (Recorded::Duplicate, None);
        }
        let last = job.recorded.len() as u32 + 1 == job.trial_end - job.order.trial_start;
        if !last || !matches!(job.state, JobState::Queued | JobState::Leased { .. }) {
            return (Recorded::New { job_done: false }, None);
        }
        (
            Recorded::New { job_done: true },
            Some(Change { job: id, attempt: job.attempt, state: JobState::Done }),
        )
    }

    /// Records trial `trial` of job `id`, from any attempt (see [`Scheduler::check`]).
    pub fn record(&mut self, id: u64, trial: u32) -> (Recorded, Option<Change>) {
        let (recorded, change) = self.check(id, trial);
        let Some(job) = self.jobs.get_mut(&id) else { return (recorded, change) };
        if matches!(recorded, Recorded::New { .. }) {
            job.recorded.insert(trial);
        }
        if change.is_none() {
            return (recorded, None);
        }
        if let JobState::Leased { worker, .. } = &job.state
            && let Some(set) = self.leases.get_mut(worker)
        {
            set.remove(&id);
        }
        self.queue.remove(&job.order);
        job.state = JobState::Done;
        let experiment = job.experiment.clone();
        self.ended(&experiment, false);
        (recorded, change)
    }

    /// A worker gives a job back: with an error it counts as a failed attempt,
    /// without one (shutdown) it is requeued as is. Ignored unless `worker` holds
    /// that attempt's lease.
    pub fn release(&mut self, worker: &str, id: u64, attempt: u32, error: Option<String>) -> Option<Change> {
        let job = self.jobs.get(&id)?;
        let holds =
            job.attempt == attempt && matches!(&job.state, JobState::Leased { worker: w, .. } if w == worker);
        if !holds {
            return None;
        }
        let counts = error.is_some();
        Some(self.retry(id, error.unwrap_or_default(), counts))
    }

    /// Cancels every unfinished job of an experiment.
    pub fn cancel(&mut self, experiment: &str) -> Vec<Change> {
        if let Some(counts) = self.open.get_mut(experiment) {
            counts.0 = 0;
        }
        let mut changes = Vec::new();
        for job in self.jobs.values_mut().filter(|j| j.experiment == experiment) {
            if matches!(job.state, JobState::Queued | JobState::Leased { .. }) {
                if let JobState::Leased { worker, .. } = &job.state
                    && let Some(set) = self.leases.get_mut(worker)
                {
                    set.remove(&job.id);
                }
                self.queue.remove(&job.order);
                job.state = JobState::Cancelled;
                changes.push(Change { job: job.id, attempt: job.attempt, state: JobState::Cancelled });
            }
        }
        changes.sort_by_key(|c| c.job);
        changes
    }

    /// Skips a job its experiment no longer needs (the stopping rule stopped its arm
    /// before the job's first trial): queued or leased, it ends without failing, and a
    /// lease on it is revoked at the holder's next heartbeat. Reports of its trials
    /// still record them (execution is at least once; the results leave them out).
    pub fn skip(&mut self, id: u64) -> Option<Change> {
        let job = self.jobs.get_mut(&id)?;
        match &job.state {
            JobState::Queued => {
                self.queue.remove(&job.order);
            }
            JobState::Leased { worker, .. } => {
                if let Some(set) = self.leases.get_mut(worker) {
                    set.remove(&id);
                }
            }
            _ => return None,
        }
        job.state = JobState::Skipped;
        let change = Change { job: id, attempt: job.attempt, state: JobState::Skipped };
        let experiment = job.experiment.clone();
        self.ended(&experiment, false);
        Some(change)
    }

    /// Workers holding at least one lease now.
    pub fn active_workers(&self) -> usize {
        self.leases.values().filter(|s| !s.is_empty()).count()
    }

    /// Jobs leased to `worker` now.
    pub fn leased_to(&self, worker: &str) -> Vec<u64> {
        self.leases.get(worker).map(|s| s.iter().copied().collect()).unwrap_or_default()
    }
}

/// Splits `trials` into consecutive batches of at most `batch` (one job each).
pub fn plan_batches(trials: std::ops::Range<u32>, batch: u32) -> Vec<std::ops::Range<u32>> {
    let batch = batch.max(1);
    (trials.start..trials.end).step_by(batch as usize).map(|s| s..(s + batch).min(trials.end)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_are_stored_by_name_and_read_back() {
        for &s in JobStatus::ALL {
            assert_eq!(s.as_str().parse::<JobStatus>(), Ok(s));
        }
        for &s in ExperimentState::ALL {
            assert_eq!(s.to_string().parse::<ExperimentState>(), Ok(s));
        }
        assert_eq!(JobState::Leased { worker: "w".into(), expires_ms: 3 }.status(), JobStatus::Leased);
        use JobStatus as J;
        for (jobs, stage) in [
            (&[][..], StageState::Waiting),
            (&[J::Done, J::Failed, J::Leased], StageState::Failed),
            (&[J::Cancelled, J::Done], StageState::Cancelled),
            (&[J::Done, J::Done], StageState::Done),
            (&[J::Done, J::Leased, J::Queued], StageState::Running),
            (&[J::Done, J::Queued], StageState::Queued),
            (&[J::Done, J::Skipped], StageState::Stopped),
            (&[J::Skipped, J::Leased], StageState::Running),
        ] {
            assert_eq!(StageState::of(jobs), stage, "{jobs:?}");
        }
        assert_eq!(
            "paused".parse::<ExperimentState>(),
            Err("ExperimentState \"paused\" is unknown: expected one of running, done, failed, cancelled"
                .into())
        );
    }

    fn job(id: u64, arm: u32, trials: std::ops::Range<u32>) -> Job {
        Job {
            id,
            experiment: "e".into(),
            order: Order { experiment: 0, round: 0, phase: 0, trial_start: trials.start, arm },
            need: Need::Any,
            trial_end: trials.end,
            attempt: 0,
            state: JobState::Queued,
            recorded: BTreeSet::new(),
        }
    }

    const CPU: Capabilities =
        Capabilities { slots: 2, cores: 2, cuda_devices: 0, free_memory_bytes: 1 << 30, can_train: true };
    const GPU: Capabilities = Capabilities { cuda_devices: 1, ..CPU };
    const ROLLOUTS_ONLY: Capabilities = Capabilities { can_train: false, ..CPU };

    #[test]
    fn trainings_fit_the_workers_their_placement_names() {
        use Placement::*;
        let train = Need::Train;
        // (need, worker, a gpu trainer is live) -> fits
        for (need, worker, gpu_live, fits_it) in [
            (Need::Any, ROLLOUTS_ONLY, true, true),
            (Need::Any, GPU, false, true),
            (train(Any), CPU, false, true),
            (train(Any), CPU, true, false),
            (train(Any), GPU, true, true),
            (train(Any), ROLLOUTS_ONLY, false, false),
            (train(Gpu), CPU, false, false),
            (train(Gpu), GPU, true, true),
            (train(Gpu), Capabilities { can_train: false, ..GPU }, true, false),
            (train(Cpu), GPU, true, false),
            (train(Cpu), CPU, true, true),
        ] {
            assert_eq!(fits(need, &worker, gpu_live), fits_it, "{need:?} on {worker:?}, gpu live {gpu_live}");
        }
        // (need, live workers) -> what it waits for
        for (need, live, wait) in [
            (Need::Any, &[][..], Some(Wait::Worker)),
            (Need::Any, &[ROLLOUTS_ONLY][..], None),
            (train(Any), &[][..], Some(Wait::Worker)),
            (train(Any), &[CPU][..], None),
            (train(Any), &[CPU, GPU][..], None),
            (train(Any), &[ROLLOUTS_ONLY][..], Some(Wait::Trainer)),
            (train(Gpu), &[CPU, ROLLOUTS_ONLY][..], Some(Wait::Gpu)),
            (train(Gpu), &[CPU, GPU][..], None),
            (train(Cpu), &[GPU][..], Some(Wait::Cpu)),
            (train(Cpu), &[GPU, CPU][..], None),
        ] {
            assert_eq!(wait_for(need, live), wait, "{need:?} with {live:?}");
        }
        assert_eq!(Wait::Gpu.to_string(), "waiting for a gpu worker");
        assert_eq!(GPU.to_string(), "2 slots, 2 cores, 1 CUDA devices, 1.0 GiB available");
        assert_eq!(
            ROLLOUTS_ONLY.to_string(),
            "2 slots, 2 cores, 0 CUDA devices, 1.0 GiB available, rollouts only"
        );
    }

    /// A training job (first in order) among rollouts: each worker leases what fits it,
    /// in order, and a training placed on any worker moves to a CPU one once the GPU
    /// worker falls silent.
    #[test]
    fn leases_skip_the_jobs_a_worker_does_not_fit() {
        let placed = |placement| {
            let mut s = Scheduler::new(Policy { lease_ttl_ms: 100, max_attempts: 2 });
            s.insert(Job { need: Need::Train(placement), ..job(0, 0, 0..1) });
            for id in 1..4 {
                s.insert(job(id, id as u32, 0..1));
            }
            s
        };
        let leased = |grants: Vec<Grant>| grants.iter().map(|g| g.job).collect::<Vec<_>>();

        let mut s = placed(Placement::Gpu);
        s.register("cpu", CPU, 0);
        assert_eq!(s.waiting(0, 0), Some(Wait::Gpu));
        assert_eq!(s.waiting(1, 0), None);
        assert_eq!(leased(s.lease("cpu", 2, 0).0), [1, 2]);
        s.register("gpu", GPU, 10);
        assert_eq!(s.waiting(0, 10), None);
        assert_eq!(leased(s.lease("gpu", 2, 10).0), [0, 3]);

        let mut s = placed(Placement::Any);
        s.register("cpu", CPU, 0);
        s.register("gpu", GPU, 0);
        assert_eq!(leased(s.lease("cpu", 1, 50).0), [1], "a live gpu worker is preferred");
        assert_eq!(leased(s.lease("cpu", 1, 150).0), [0], "the gpu worker fell silent");
        assert_eq!(s.live_workers(150).map(|(id, _)| id).collect::<Vec<_>>(), ["cpu"]);
        s.restore("gpu", GPU, 150);
        assert_eq!(s.live_workers(150).count(), 1, "restoring keeps what was heard");
        // Restored at a restart: live for a TTL of grace, heard once it leases.
        s.restore("gpu-from-before", GPU, 150);
        let heard = |s: &Scheduler| s.workers().find(|(id, _)| *id == "gpu-from-before").unwrap().1.heard;
        assert!(!heard(&s));
        assert_eq!(s.live_workers(160).count(), 2);
        assert_eq!(leased(s.lease("gpu-from-before", 1, 160).0), [2]);
        assert!(heard(&s));
        assert_eq!(s.live_workers(255).count(), 1, "the other one fell silent");

        let mut s = placed(Placement::Cpu);
        s.register("gpu", GPU, 0);
        assert_eq!(leased(s.lease("gpu", 4, 0).0), [1, 2, 3]);
        assert_eq!(s.waiting(0, 0), Some(Wait::Cpu));
        s.register("rollouts-only", ROLLOUTS_ONLY, 0);
        assert_eq!(leased(s.lease("rollouts-only", 4, 0).0), Vec::<u64>::new());
        assert_eq!(leased(s.lease("never-registered", 4, 0).0), [0], "it trains on the CPU");
        assert_eq!(s.waiting(0, 0), None, "a leased job waits for nothing");
    }

    fn scheduler() -> Scheduler {
        let mut s = Scheduler::new(Policy { lease_ttl_ms: 100, max_attempts: 2 });
        let jobs = plan_batches(0..4, 2).into_iter().flat_map(|t| [(0, t.clone()), (1, t)]);
        for (id, (arm, trials)) in jobs.enumerate() {
            s.insert(job(id as u64, arm, trials));
        }
        s
    }

    #[test]
    fn batches_cover_the_trials() {
        assert_eq!(plan_batches(0..5, 2), [0..2, 2..4, 4..5]);
        assert_eq!(plan_batches(10..14, 10), vec![10..14; 1]);
        assert_eq!(plan_batches(3..3, 10), []);
    }

    /// Jobs come out in (round, trial, arm) order: arm 0 and 1 of trials 0..2 first.
    #[test]
    fn leases_follow_the_order() {
        let mut s = scheduler();
        let (grants, changes) = s.lease("w1", 3, 0);
        let ids: Vec<u64> = grants.iter().map(|g| g.job).collect();
        assert_eq!(ids, [0, 1, 2]);
        assert_eq!(grants[0].pending, [0, 1]);
        assert_eq!(changes[0].state, JobState::Leased { worker: "w1".into(), expires_ms: 100 });
        assert_eq!(s.queued(), 1);
        assert_eq!(s.leased_to("w1"), [0, 1, 2]);
        assert_eq!(s.active_workers(), 1);
    }

    /// A heartbeat at 80 moves the deadline to 180: at 150 nothing expires, at 180
    /// the job returns with attempt 1, and the old holder's next heartbeat is revoked.
    #[test]
    fn heartbeats_renew_and_silence_expires() {
        let mut s = scheduler();
        s.lease("w1", 1, 0);
        assert!(s.heartbeat("w1", &[(0, 0)], 80).is_empty());
        assert!(s.expire(150).is_empty());
        let changes = s.expire(180);
        assert_eq!(changes, [Change { job: 0, attempt: 1, state: JobState::Queued }]);
        assert_eq!(s.heartbeat("w1", &[(0, 0)], 181), [(0, 0)]);
        // The job goes out again first (its order is first) with its new attempt.
        let (grants, _) = s.lease("w2", 1, 200);
        assert_eq!((grants[0].job, grants[0].attempt), (0, 1));
        // Past max attempts (2) it fails with the reason.
        let changes = s.expire(300);
        assert_eq!(changes[0].state, JobState::Failed { reason: "lease expired (no heartbeat)".into() });
        assert_eq!(s.lease("w3", 10, 301).0.iter().filter(|g| g.job == 0).count(), 0);
    }

    /// Reports count once per trial whoever sends them; the last trial finishes the
    /// job, and a late report of the expired attempt is a duplicate.
    #[test]
    fn trials_count_exactly_once() {
        let mut s = scheduler();
        s.lease("w1", 1, 0);
        assert_eq!(s.record(0, 0).0, Recorded::New { job_done: false });
        assert_eq!(s.record(0, 0).0, Recorded::Duplicate);
        s.expire(100);
        // Re-leased: only trial 1 is still pending.
        let (grants, _) = s.lease("w2", 1, 100);
        assert_eq!(grants[0].pending, [1]);
        let (r, change) = s.record(0, 1);
        assert_eq!(r, Recorded::New { job_done: true });
        assert_eq!(change.unwrap().state, JobState::Done);
        // The first worker, late, reports trial 1 too.
        assert_eq!(s.record(0, 1).0, Recorded::Duplicate);
        assert_eq!(s.record(0, 7).0, Recorded::Unknown);
        assert_eq!(s.record(99, 0).0, Recorded::Unknown);
        assert_eq!(s.heartbeat("w2", &[(0, 1)], 120), [(0, 1)], "a done job is revoked");
    }

    /// `check` says what `record` would do and changes nothing: after it (as after a
    /// failed commit) the trial is still pending and the job still leased.
    #[test]
    fn check_changes_nothing() {
        let mut s = scheduler();
        s.lease("w1", 1, 0);
        assert_eq!(s.record(0, 0).0, Recorded::New { job_done: false });
        let (r, change) = s.check(0, 1);
        assert_eq!(r, Recorded::New { job_done: true });
        assert_eq!(change, Some(Change { job: 0, attempt: 0, state: JobState::Done }));
        assert_eq!(s.job(0).unwrap().pending(), [1]);
        assert!(matches!(s.job(0).unwrap().state, JobState::Leased { .. }));
        assert_eq!(s.check(0, 0).0, Recorded::Duplicate);
        assert_eq!(s.check(0, 2).0, Recorded::Unknown);
        assert_eq!(s.record(0, 1), (r, change));
    }

    /// Progress is counted as jobs end: running while any is open, then done, or
    /// failed if one failed.
    #[test]
    fn progress_counts_open_and_failed_jobs() {
        let mut s = scheduler();
        assert_eq!(s.progress("e"), Progress::Running);
        s.lease("w", 4, 0);
        for (job, trials) in [(0, 0..2), (1, 0..2), (2, 2..4)] {
            for t in trials {
                s.record(job, t);
            }
        }
        assert_eq!(s.progress("e"), Progress::Running);
        s.release("w", 3, 0, Some("boom".into()));
        s.lease("w", 1, 1);
        s.release("w", 3, 1, Some("boom".into()));
        assert_eq!(s.progress("e"), Progress::Failed);
        let mut t = scheduler();
        t.cancel("e");
        assert_eq!(t.progress("e"), Progress::Done);
        assert_eq!(t.progress("unknown"), Progress::Done);
    }

    #[test]
    fn releases_requeue_and_errors_count() {
        let mut s = scheduler();
        s.lease("w1", 2, 0);
        // Someone else cannot release it.
        assert_eq!(s.release("w2", 0, 0, None), None);
        assert_eq!(s.release("w1", 0, 0, None), Some(Change { job: 0, attempt: 0, state: JobState::Queued }));
        let c = s.release("w1", 1, 0, Some("policy crashed".into())).unwrap();
        assert_eq!((c.attempt, c.state), (1, JobState::Queued));
        let (grants, _) = s.lease("w1", 2, 10);
        assert_eq!(grants.iter().map(|g| (g.job, g.attempt)).collect::<Vec<_>>(), [(0, 0), (1, 1)]);
        let c = s.release("w1", 1, 1, Some("policy crashed again".into())).unwrap();
        assert_eq!(c.state, JobState::Failed { reason: "policy crashed again".into() });
    }

    #[test]
    fn cancel_stops_unfinished_jobs_and_restarts_requeue_leases() {
        let mut s = scheduler();
        s.lease("w1", 1, 0);
        let changes = s.cancel("e");
        assert_eq!(changes.len(), 4);
        assert_eq!(s.queued(), 0);
        assert_eq!(s.heartbeat("w1", &[(0, 0)], 10), [(0, 0)]);

        // A job loaded as leased with one trial recorded is queued with that trial done.
        let mut restarted = Scheduler::new(Policy::default());
        let mut j = job(5, 0, 0..2);
        j.state = JobState::Leased { worker: "gone".into(), expires_ms: 1 };
        j.recorded.insert(0);
        restarted.insert(j);
        let (grants, _) = restarted.lease("w", 1, 0);
        assert_eq!(grants, [Grant { job: 5, attempt: 0, pending: vec![1] }]);
        let mut complete = job(6, 0, 0..1);
        complete.recorded.insert(0);
        restarted.insert(complete);
        assert_eq!(restarted.job(6).unwrap().state, JobState::Done);
    }

    /// A skipped job ends without failing: out of the queue, its lease revoked at the
    /// next heartbeat, the experiment done once nothing else is open; a late report of
    /// one of its trials is still recorded, and it stays skipped.
    #[test]
    fn skipped_jobs_end_without_failing_and_still_record_late_trials() {
        let mut s = scheduler();
        let (grants, _) = s.lease("w1", 1, 0);
        let leased = grants[0].job;
        let open: Vec<u64> = s.jobs().map(|j| j.id).filter(|&id| id != leased).collect();
        assert_eq!(s.skip(leased).map(|c| c.state), Some(JobState::Skipped));
        assert_eq!(s.heartbeat("w1", &[(leased, 0)], 10), [(leased, 0)]);
        assert_eq!(s.active_workers(), 0);
        assert_eq!(s.record(leased, 0), (Recorded::New { job_done: false }, None));
        assert_eq!(s.job(leased).unwrap().state, JobState::Skipped);
        assert_eq!(s.skip(leased), None, "skipping twice changes nothing");
        assert_eq!(s.progress("e"), Progress::Running);
        for id in open {
            assert!(s.skip(id).is_some());
        }
        assert_eq!((s.queued(), s.progress("e")), (0, Progress::Done));
        assert!(s.lease("w2", 4, 20).0.is_empty());
    }
}
