//! Every value check of a spec, in one place: TOML parsing points the error at its
//! key ([`Field`]), and the coordinator runs the same checks on what it is sent.

use super::*;

impl Spec {
    /// Checks every value; the error names the field it is about.
    pub fn check(&self) -> Result<(), (Field, String)> {
        self.check_basics()?;
        self.check_demos()?;
        self.check_train()?;
        self.check_replicates()?;
        self.check_arms()?;
        self.check_rounds()?;
        self.check_stopping()?;
        self.check_confirm()
    }

    /// `[confirm]`, and a confirmation's record of what it confirms.
    fn check_confirm(&self) -> Result<(), (Field, String)> {
        if let Some(c) = &self.confirm {
            limits::count("confirm.trials", c.trials.into(), 1, limits::TRIALS.into())
                .and_then(|()| limits::jobs("confirm.trials", c.trials, self.batch.min(c.trials)))
                .map_err(|e| (Field::Confirm, format!("[confirm]: {e}")))?;
        }
        if let Some(c) = &self.confirms {
            if self.confirm.is_some() {
                return Err((
                    Field::Confirm,
                    "a confirmation does not confirm itself: drop [confirm]".to_owned(),
                ));
            }
            if c.arms.len() != self.arms.len() {
                return Err((
                    Field::Confirm,
                    format!("confirms.arms lists {} policies for {} arms", c.arms.len(), self.arms.len()),
                ));
            }
        }
        Ok(())
    }

    /// The task, name, counts, confidence, execution, idle detector and policies.
    fn check_basics(&self) -> Result<(), (Field, String)> {
        if !TASKS.contains(&self.task.as_str()) {
            return Err((
                Field::Task,
                format!("task = {:?} is unknown: expected one of {}", self.task, TASKS.join(", ")),
            ));
        }
        if self.name.trim().is_empty() {
            return Err((Field::Name, "name is empty".to_owned()));
        }
        limits::count("trials", self.trials.into(), 1, limits::TRIALS.into())
            .map_err(|e| (Field::Trials, e))?;
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err((
                Field::Confidence,
                format!("confidence = {}: expected 0 < confidence < 1", self.confidence),
            ));
        }
        limits::count("batch", self.batch.into(), 1, limits::TRIALS.into())
            .and_then(|()| limits::jobs("trials", self.trials, self.batch))
            .map_err(|e| (Field::Batch, e))?;
        if let Some(steps) = self.max_steps {
            limits::count("max_steps", steps.into(), 1, limits::STEPS.into())
                .map_err(|e| (Field::MaxSteps, e))?;
        }
        limits::count("execution.open_loop", self.execution.open_loop.into(), 1, limits::CHUNK.into())
            .map_err(|e| (Field::Execution, e))?;
        if let Some(m) = self.execution.ensemble
            && !(m.is_finite() && m >= 0.0)
        {
            return Err((Field::Execution, format!("execution.ensemble = {m}: expected a weight >= 0")));
        }
        if let Some(idle) = &self.idle {
            idle.validate().map_err(|e| (Field::Idle, format!("[idle]: {e}")))?;
        }
        // Over the wire a spec arrives as JSON, which names artifacts without the parser's
        // check: only content ids may name one (a path would probe the coordinator's disk).
        if let Some((key, PolicyRef::Artifact(id))) = self
            .policies
            .iter()
            .find(|(_, p)| matches!(p, PolicyRef::Artifact(id) if !crate::bundle::is_hash(id)))
        {
            return Err((
                Field::Policies,
                format!("policies.{key}: artifact {id:?} is not a 64-digit hex SHA-256"),
            ));
        }
        if let Some((key, PolicyRef::Served { url, .. })) = self.policies.iter().find(|(_, p)| {
            matches!(p, PolicyRef::Served { url, .. } if !(url.starts_with("http://") || url.starts_with("https://")))
        }) {
            return Err((Field::Policies, format!("policies.{key}: served = {url:?}: expected an http:// or https:// URL")));
        }
        if self.policies.is_empty() && self.train.is_empty() {
            return Err((
                Field::Policies,
                "no policies: name at least one in [policies] or train one with [train.NAME]".to_owned(),
            ));
        }
        Ok(())
    }

    /// `[demos]`: its counts and pauses, and that something uses them.
    fn check_demos(&self) -> Result<(), (Field, String)> {
        if let Some(demos) = &self.demos {
            if let Some(from) = &demos.from {
                // What scripts demonstrations would silently do nothing beside `from`.
                let scripted = [
                    (demos.episodes != 0).then(|| format!("episodes = {}", demos.episodes)),
                    (demos.seed != 0).then(|| format!("seed = {}", demos.seed)),
                    (demos.batch != default_demo_batch()).then(|| format!("batch = {}", demos.batch)),
                    (demos.pauses != PauseConfig::default()).then(|| "[demos.pauses]".to_owned()),
                ];
                if let Some(key) = scripted.into_iter().flatten().next() {
                    return Err((
                        Field::Demos,
                        format!(
                            "[demos]: from = {:?} gives recorded demonstrations, and {key} scripts them: give one or the other",
                            String::from(from.clone())
                        ),
                    ));
                }
            } else {
                limits::count("episodes", demos.episodes.into(), 1, limits::DEMOS.into())
                    .and_then(|()| limits::count("batch", demos.batch.into(), 1, limits::DEMOS.into()))
                    .and_then(|()| limits::jobs("episodes", demos.episodes, demos.batch))
                    .map_err(|e| (Field::Demos, format!("[demos]: {e}")))?;
                demos.pauses.validate().map_err(|e| (Field::Demos, format!("[demos.pauses]: {e}")))?;
            }
            // A given policy's rounds may replay flywheel's demonstrations.
            if self.train.is_empty() && !self.round_data().is_some_and(RoundData::uses_demos) {
                return Err((
                    Field::Demos,
                    "[demos] are collected but neither a [train.NAME] nor the rounds' data uses them"
                        .to_owned(),
                ));
            }
        }
        Ok(())
    }

    /// Each `[train.NAME]`: it has demos, a unique name, a valid config, chunks at least the open loop.
    fn check_train(&self) -> Result<(), (Field, String)> {
        for (name, config) in &self.train {
            let field = || Field::Train(name.clone());
            if self.demos.is_none() {
                return Err((field(), format!("[train.{name}] needs [demos] to train on")));
            }
            if self.policies.contains_key(name) {
                return Err((
                    field(),
                    format!("[train.{name}]: {name:?} is also in [policies]: policy names must be unique"),
                ));
            }
            config.validate().map_err(|e| (field(), format!("[train.{name}]: {e}")))?;
            if self.execution.ensemble.is_none() && self.execution.open_loop > config.chunk {
                return Err((
                    field(),
                    format!(
                        "[train.{name}]: chunk = {} is shorter than execution.open_loop = {}: its rollouts (checkpoint selection, evaluation) execute that many actions of each chunk",
                        config.chunk, self.execution.open_loop
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `replicates`, and the replicate each expanded arm names.
    fn check_replicates(&self) -> Result<(), (Field, String)> {
        if !(1..=MAX_REPLICATES).contains(&self.replicates) {
            return Err((
                Field::Replicates,
                format!("replicates = {}: expected 1 to {MAX_REPLICATES}", self.replicates),
            ));
        }
        // A confirmation runs the replicates' trained policies as given artifacts.
        if self.replicates > 1 && self.train.is_empty() && self.confirms.is_none() {
            return Err((
                Field::Replicates,
                format!(
                    "replicates = {}: replicates are independent trainings, but the spec trains no policy ([train.NAME])",
                    self.replicates
                ),
            ));
        }
        if let Some((arm, r)) = self
            .arms
            .iter()
            .find_map(|a| a.replicate.as_ref().filter(|r| r.index >= self.replicates).map(|r| (a, r)))
        {
            return Err((
                Field::Replicates,
                format!(
                    "arm {:?} is replicate {} of {}, but replicates = {}",
                    arm.name, r.index, r.arm, self.replicates
                ),
            ));
        }
        Ok(())
    }

    /// `[[arms]]`: unique names, known policies, valid strategies and improvements.
    fn check_arms(&self) -> Result<(), (Field, String)> {
        if self.arms.is_empty() {
            return Err((Field::Arms, "arms is empty: define at least one [[arms]]".to_owned()));
        }
        if self.arms.len() > limits::ARMS {
            return Err((
                Field::Arms,
                format!("{} arms: expected at most {}", self.arms.len(), limits::ARMS),
            ));
        }
        for (i, arm) in self.arms.iter().enumerate() {
            if arm.name.trim().is_empty() {
                return Err((Field::ArmName(i), "arm name is empty".to_owned()));
            }
            if self.arms[..i].iter().any(|a| a.name == arm.name) {
                return Err((
                    Field::ArmName(i),
                    format!("arm {:?} is defined twice: arm names must be unique", arm.name),
                ));
            }
            if !self.policies.contains_key(&arm.policy) && !self.train.contains_key(&arm.policy) {
                let known: Vec<&str> =
                    self.policies.keys().chain(self.train.keys()).map(String::as_str).collect();
                return Err((
                    Field::ArmPolicy(i),
                    format!(
                        "arm {:?}: policy = {:?} is not in [policies] or [train] ({})",
                        arm.name,
                        arm.policy,
                        known.join(", ")
                    ),
                ));
            }
            arm.strategy
                .validate()
                .map_err(|e| (Field::ArmStrategy(i), format!("arm {:?}: {e}", arm.name)))?;
            if let Some(PolicyRef::Served { url, .. }) = self.policies.get(&arm.policy) {
                if arm.improve.is_some() {
                    return Err((
                        Field::ArmImprove(i),
                        format!(
                            "arm {:?}: policy {:?} is served at {url}, and flywheel fine-tunes only the policies it \
                             holds: drop improve (export the arm's rollouts to train it elsewhere)",
                            arm.name, arm.policy
                        ),
                    ));
                }
                if matches!(arm.strategy, Strategy::PauseFiltered { .. }) {
                    return Err((
                        Field::ArmStrategy(i),
                        format!(
                            "arm {:?}: pause-filtered runs a policy flywheel trained with filter_small_actions; {:?} \
                             is served at {url} (run it with base and a longer execution.open_loop)",
                            arm.name, arm.policy
                        ),
                    ));
                }
            }
            if let Some(improve) = &arm.improve {
                let field = || Field::ArmImprove(i);
                if self.rounds.is_none() {
                    return Err((
                        field(),
                        format!("arm {:?}: improve needs a [rounds] table (count, rollouts)", arm.name),
                    ));
                }
                improve
                    .recipe
                    .validate()
                    .map_err(|e| (field(), format!("arm {:?}: improve: {e}", arm.name)))?;
                if let Some(other) = &improve.collect
                    && !self.arms.iter().any(|a| &a.name == other)
                {
                    let names: Vec<&str> = self.arms.iter().map(|a| a.name.as_str()).collect();
                    return Err((
                        field(),
                        format!(
                            "arm {:?}: improve.collect = {other:?} is not an arm ({})",
                            arm.name,
                            names.join(", ")
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// `[rounds]`: its counts, the collection trials, the learning rate, its data and recipe.
    fn check_rounds(&self) -> Result<(), (Field, String)> {
        if let Some(rounds) = &self.rounds {
            let bad = |m: String| Err((Field::Rounds, format!("[rounds]: {m}")));
            for (key, value, max) in [
                ("count", rounds.count, limits::ROUNDS),
                ("rollouts", rounds.rollouts, limits::TRIALS),
                ("epochs", rounds.epochs, limits::EPOCHS),
                ("batch", rounds.batch, limits::TRAIN_BATCH),
            ] {
                if let Err(e) = limits::count(key, value.into(), 1, max.into()) {
                    return bad(e);
                }
            }
            if let Err(e) = limits::jobs("rollouts", rounds.rollouts, self.batch) {
                return bad(e);
            }
            if let Some(t) = rounds.trials
                && !(1..=self.trials).contains(&t)
            {
                return bad(format!(
                    "trials = {t}: expected 1 to the spec's trials ({}), so that evaluation and collection never share a start state",
                    self.trials
                ));
            }
            if !(rounds.lr.is_finite() && rounds.lr > 0.0) {
                return bad(format!("lr = {}: expected a positive learning rate", rounds.lr));
            }
            let data = self.round_data().expect("rounds exist");
            if data.uses_demos() && self.demos.is_none() {
                return bad(format!(
                    "data = {:?} replays demonstrations, but the spec has no [demos] table: add one, or use data = \"rollouts\"",
                    data.name()
                ));
            }
            if let Err(e) = self.fine_tune_config(Recipe::Bc, 1).expect("rounds exist").validate() {
                return bad(e);
            }
            if !self.arms.iter().any(|a| a.improve.is_some()) {
                return bad("no arm has improve = { recipe = ... }: nothing to improve".to_owned());
            }
        }
        Ok(())
    }

    /// `[stopping]`: the keys that go with its rule, and their ranges.
    fn check_stopping(&self) -> Result<(), (Field, String)> {
        let Some(stopping) = &self.stopping else { return Ok(()) };
        let bad = |m: String| Err((Field::Stopping, format!("[stopping]: {m}")));
        if stopping.rule == StopRuleName::Fixed {
            let given = [
                ("precision", stopping.precision.is_some()),
                ("min_trials", stopping.min_trials.is_some()),
                ("max_trials", stopping.max_trials.is_some()),
                ("sequence", stopping.sequence != Default::default()),
                ("family", stopping.family != Default::default()),
            ];
            if let Some((key, _)) = given.iter().find(|(_, g)| *g) {
                return bad(format!(
                    "{key} is a setting of rule = \"anytime\": rule = \"fixed\" runs every trial"
                ));
            }
            return Ok(());
        }
        if self.arms.len() < 2 {
            return bad(
                "rule = \"anytime\" compares each arm with the first, but the spec has one arm".to_owned()
            );
        }
        if let Some(p) = stopping.precision
            && !(p.is_finite() && p > 0.0 && p < 1.0)
        {
            return bad(format!(
                "precision = {p}: expected a half-width between 0 and 1 (0.03 for 3 points)"
            ));
        }
        if let Some(m) = stopping.min_trials
            && !(1..=self.trials).contains(&m)
        {
            return bad(format!("min_trials = {m}: expected 1 to the spec's trials ({})", self.trials));
        }
        if let Some(m) = stopping.max_trials
            && m != self.trials
        {
            return bad(format!(
                "max_trials = {m}: an arm runs at most the spec's trials ({}): set trials = {m} instead",
                self.trials
            ));
        }
        Ok(())
    }
}
