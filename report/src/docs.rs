//! The pages of `docs/results`: `README.md` (per task: how it was made, the result
//! tables, the figures, the variance per coordinate, the idle measures) and
//! `claims.md` (each claim of the paper beside our number), as pure functions of the
//! experiments `flywheel publish` recorded ([`Published`]).
//!
//! Their outline, the headings and every table's header row ([`outline`]), depends on
//! the tasks and nothing else, so that CI can check that the committed pages are what
//! the commands they name write, on the smoke specs.

use flywheel_core::bundle::short;
use flywheel_core::published::{
    COMPARED, Parting, Published, Verdict, arm_line, arms, failures_idle, last_round, share, utc, variance,
};
use flywheel_core::results::{self, Paired};
use flywheel_core::stats::{Interval, PairedInterval};

/// The file names in a published directory.
pub const README: &str = "README.md";
pub const CLAIMS: &str = "claims.md";
/// Each task's record: `TASK/published.json`.
pub const RECORD: &str = "published.json";
/// The hand-written discussion the claims link to.
pub const DISCUSSION: &str = "discussion.md";

/// Cells as a Markdown table, the first row the header; `|` in a cell is escaped.
pub fn markdown_table(cells: &[Vec<String>]) -> String {
    let line = |row: &[String]| {
        let cells: Vec<String> = row.iter().map(|c| c.replace('|', "\\|")).collect();
        format!("| {} |\n", cells.join(" | "))
    };
    let Some((header, body)) = cells.split_first() else { return String::new() };
    let mut out = line(header);
    out += &format!("|{}\n", " --- |".repeat(header.len()));
    for row in body {
        out += &line(row);
    }
    out
}

/// The headings and each table's header row of a Markdown page, in order: what stays
/// the same between a smoke run and a full one.
pub fn outline(markdown: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_table = false;
    let mut in_fence = false;
    for line in markdown.lines() {
        if line.starts_with("```") {
            in_fence = !in_fence;
            continue;
        }
        if in_fence {
            continue;
        }
        if line.starts_with('#') {
            out.push(line.trim_end().to_owned());
        }
        let row = line.starts_with('|');
        if row && !in_table {
            out.push(line.trim_end().to_owned());
        }
        in_table = row;
    }
    out
}

fn pct(x: f64) -> String {
    format!("{:.1}%", 100.0 * x)
}

fn points(p: Option<&Paired>) -> String {
    match p.filter(|p| p.trials > 0) {
        Some(p) => format!(
            "{:+.1} [{:+.1}, {:+.1}] (n {}, p {:.3})",
            100.0 * p.difference,
            100.0 * p.interval.lo,
            100.0 * p.interval.hi,
            p.trials,
            p.p_value
        ),
        None => "-".into(),
    }
}

fn interval(i: Interval) -> String {
    format!("[{:.1}, {:.1}]", 100.0 * i.lo, 100.0 * i.hi)
}

fn sci(x: Option<f64>) -> String {
    x.map_or("-".into(), |v| format!("{v:.2e}"))
}

fn ratio(idle: Option<f64>, active: Option<f64>) -> String {
    match (idle, active) {
        (Some(i), Some(a)) if a > 0.0 => format!("{:.2}", i / a),
        _ => "-".into(),
    }
}

/// `1 h 02 min`, or `42 s` under a minute.
fn hours(ms: u64) -> String {
    let minutes = ms / 60_000;
    if minutes == 0 {
        return format!("{} s", ms / 1000);
    }
    format!("{} h {:02} min", minutes / 60, minutes % 60)
}

/// What state the experiment was in when published.
fn state_line(p: &Published) -> String {
    let r = &p.results;
    let counted: u64 = r.rows.iter().map(|row| row.summary.episodes).sum();
    let planned: u64 = r.rows.iter().map(|row| u64::from(row.planned.unwrap_or(r.trials_per_arm))).sum();
    let mut line = if r.state == "done" {
        format!("**done**: {counted} evaluation episodes counted")
    } else {
        format!(
            "**{}, not finished**: {counted} evaluation episodes counted so far, of up to {planned} in the rows \
             that exist yet; every number below is provisional",
            r.state
        )
    };
    // What stopping saved is known once every arm has stopped or run out.
    if let Some(saving) = results::saving_line(r).filter(|_| r.state == "done") {
        line += &format!("; {}", saving.trim_end());
    }
    line + "."
}

/// The commands that make and publish a task's numbers into the folder `out`.
pub fn commands(p: &Published, out: &str) -> Vec<String> {
    let name = &p.results.name;
    vec![
        format!("./target/release/flywheel --data-dir flywheel-data/{name} run {}", p.spec),
        format!(
            "./target/release/flywheel --data-dir flywheel-data/{name} publish {name} --spec {} --out {out}",
            p.spec
        ),
    ]
}

/// What the pages' paired intervals are, from the records' `kinds` (one per record):
/// Newcombe's, and which records still carry Wald's.
pub fn paired_note<'a>(kinds: impl IntoIterator<Item = (&'a str, PairedInterval)>) -> String {
    let wald: Vec<&str> =
        kinds.into_iter().filter(|(_, k)| *k == PairedInterval::Wald).map(|(n, _)| n).collect();
    let mut note = String::from(
        "Paired differences carry Newcombe's interval (1998, method 10: the two rates' Wilson intervals \
         and the pairs' correlation), which keeps a width when few or no trials are discordant; records \
         first published with Wald's were recomputed from the counts they hold (`flywheel pages`), so a \
         tie on every trial no longer reads [+0.0, +0.0].",
    );
    if !wald.is_empty() {
        note += &format!(" Still with Wald's, their counts not recoverable: {}.", wald.join(", "));
    }
    note
}

/// `docs/results/README.md` (or that of another folder, `out`, as the commands name it).
pub fn readme(tasks: &[Published], out: &str) -> String {
    let paired = paired_note(tasks.iter().map(|p| (p.results.task.as_str(), p.results.paired_interval)));
    let mut md = format!(
        "# Results: the paper's protocol on the ALOHA tasks\n\n\
         Written by `flywheel publish` from each experiment's database; do not edit it by hand. \
         [`claims.md`](claims.md) puts each claim of the paper beside these numbers. \
         Success rates carry Wilson intervals at the spec's confidence; differences are paired on \
         the same trial seeds (McNemar p); with replicates, each arm is paired with its own \
         replicate's base and the pairs are pooled. {paired}\n\n## Reproducing\n\n\
         `bash scripts/results.sh` runs every command below, resumably (an interrupted run goes on \
         where it stopped); `bash scripts/results.sh --smoke OUT` runs them on the smoke specs into \
         OUT, as CI does to check that these pages are what the commands write.\n\n```sh\n\
         bash scripts/setup.sh && cargo build --release --locked --bin flywheel\n",
    );
    for p in tasks {
        for c in commands(p, out) {
            md += &c;
            md.push('\n');
        }
    }
    md += "```\n";
    for p in tasks {
        md += &task_section(p);
    }
    md
}

fn task_section(p: &Published) -> String {
    let r = &p.results;
    let task = &r.task;
    let mut md = format!("\n## {task}\n\n{}\n\n### How it was made\n\n", state_line(p));
    let v = &p.provenance;
    let workers: Vec<String> = v
        .workers
        .iter()
        .map(|w| {
            format!(
                "{}: {} slots, {} cores, {} CUDA devices, {:.1} GiB free, {} jobs",
                w.name,
                w.slots,
                w.cores,
                w.cuda_devices,
                w.free_memory_bytes as f64 / f64::from(1u32 << 30),
                w.jobs
            )
        })
        .collect();
    let end = v.finished_unix_ms.map_or("not yet".to_owned(), |f| format!("{} UTC", utc(f)));
    let rows = vec![
        vec!["what".to_owned(), "value".to_owned()],
        vec!["experiment".into(), format!("`{}` ({})", r.experiment_id, r.name)],
        vec!["spec".into(), format!("[`{0}`](../../{0})", p.spec)],
        vec![
            "builds that ran it".into(),
            v.builds().iter().map(|b| format!("`{b}`")).collect::<Vec<_>>().join(", "),
        ],
        vec!["workers".into(), workers.join("; ")],
        vec!["submitted, ended".into(), format!("{} UTC, {end}", utc(v.created_unix_ms))],
        vec!["wall time".into(), hours(v.elapsed_ms(p.published_unix_ms) as u64)],
        vec![
            "episodes recorded".into(),
            match v.reused_episodes {
                0 => format!("{} ({} of slot time)", v.episodes, hours(v.episode_wall_ms)),
                reused => format!(
                    "{} ({reused} copied from identical jobs; {} of slot time for the rest)",
                    v.episodes,
                    hours(v.episode_wall_ms)
                ),
            },
        ],
        vec![
            "published by".into(),
            format!("`flywheel {}` on {}, {} UTC", p.published_by, p.machine, utc(p.published_unix_ms)),
        ],
    ];
    md += &markdown_table(&rows);
    md += "\n### Result table\n\n";
    md += &markdown_table(&results::table(r));
    let replicates = r.pooled.iter().map(|x| x.replicates.len()).max().unwrap_or(1);
    md += &format!(
        "\n### Pooled over replicates\n\n{}\n\n",
        if r.pooled.is_empty() {
            "One training draw: no replicates to pool.".to_owned()
        } else {
            format!("{replicates} training draws; differences paired within each replicate, pooled.")
        }
    );
    md += &markdown_table(&results::pooled_cells(r));
    md += &confirmation_section(r);
    md += "\n### Policies\n\n";
    for (stage, hash) in &r.policies {
        md += &format!("- {stage}: `sha256:{hash}`\n");
    }
    if r.policies.is_empty() {
        md += "- none made yet\n";
    }
    md += "\n### Figures\n\n";
    md += &figures(&p.figures);
    md += "\n### Action variance per coordinate\n\n";
    md += "The base policy's action variance at its queries in round 0, idle and non-idle (by the \
           spec's detector), per action coordinate, averaged over the replicates; grippers are in \
           0..1 units, joints in radians.\n\n";
    md += &markdown_table(&coordinate_rows(p, arms::BASE));
    md += "\n### Idle measures on base failures\n\n";
    md += &measure_section(p);
    md
}

/// The experiment's confirmations (`flywheel confirm`, `[confirm]`): every claim of the
/// tables beside the same comparison on fresh trials, and the size of the search; empty
/// without either.
fn confirmation_section(r: &results::Results) -> String {
    let mut md = String::new();
    let searched = flywheel_core::confirm::searched_text(r);
    if r.confirmations.is_empty() && searched.is_none() {
        return md;
    }
    md += "\n### Confirmation on fresh trials\n\n";
    if let Some(searched) = searched {
        md += &format!("{searched}: the table's intervals do not know it.\n\n");
    }
    for c in &r.confirmations {
        let confirmed = c.confirmed();
        md += &format!(
            "Confirmation {} (`{}`, {}): every policy above again, with its strategy, on {} fresh trials from \
             seed `{:#x}` (no experiment's, demonstrations' or selection's); {confirmed} of {} claims confirmed.\n\n",
            c.index,
            short(&c.experiment_id),
            c.state,
            c.trials,
            c.seed,
            c.claims.len()
        );
        md += &markdown_table(&flywheel_core::confirm::claim_cells(c));
        md += "\n";
    }
    md
}

/// On the claims page, where any task was confirmed: how many of its claims held on
/// how many fresh trials (the task sections of README.md list them one by one).
fn confirmed_claims(tasks: &[Published]) -> String {
    let confirmed: Vec<&Published> = tasks.iter().filter(|p| !p.results.confirmations.is_empty()).collect();
    if confirmed.is_empty() {
        return String::new();
    }
    let mut md = "\n## Confirmed on fresh trials\n\n".to_owned();
    let mut rows = vec![
        ["task", "confirmation", "fresh trials per policy", "claims confirmed", "not confirmed", "reversed"]
            .map(str::to_owned)
            .to_vec(),
    ];
    for p in confirmed {
        for c in &p.results.confirmations {
            use flywheel_core::confirm::Verdict;
            rows.push(vec![
                p.results.task.clone(),
                format!("{} (`{}`, {})", c.index, short(&c.experiment_id), c.state),
                c.trials.to_string(),
                format!("{} of {}", c.confirmed(), c.claims.len()),
                c.count(Verdict::NotConfirmed).to_string(),
                c.count(Verdict::Reversed).to_string(),
            ]);
        }
    }
    md += &markdown_table(&rows);
    md
}

/// Each figure once, its SVG shown, with links to its files (relative to the pages).
fn figures(files: &[String]) -> String {
    let files: Vec<std::path::PathBuf> = files.iter().map(std::path::PathBuf::from).collect();
    if files.is_empty() {
        return "None written.\n".into();
    }
    crate::figure_links(&files, std::path::Path::new(""), crate::Caption::Path)
}

fn coordinate_name(p: &Published, c: usize) -> String {
    p.coordinates.get(c).cloned().unwrap_or_else(|| format!("coordinate {c}"))
}

fn coordinate_rows(p: &Published, arm: &str) -> Vec<Vec<String>> {
    let v = variance(&p.results, arm);
    let mut rows =
        vec![vec!["coordinate".into(), "idle".into(), "non-idle".into(), "idle / non-idle".into()]];
    for (c, (idle, active)) in v.by_coordinate.iter().enumerate() {
        rows.push(vec![coordinate_name(p, c), sci(*idle), sci(*active), ratio(*idle, *active)]);
    }
    for (label, over) in [
        ("joints (grippers left out)", v.over(|c| !p.is_gripper_at(c))),
        ("grippers", v.over(|c| p.is_gripper_at(c))),
        ("all (the pooled number)", v.mean()),
    ] {
        let (i, a) = over.map_or((None, None), |(i, a)| (Some(i), Some(a)));
        rows.push(vec![format!("**{label}**"), sci(i), sci(a), ratio(i, a)]);
    }
    rows
}

fn measure_name(m: &flywheel_core::idle::Measure) -> String {
    match m {
        flywheel_core::idle::Measure::Step => "per step (joints)".into(),
        flywheel_core::idle::Measure::Chunk { len } => format!("per chunk of {len} (joints)"),
        flywheel_core::idle::Measure::Prediction => "per prediction (actions)".into(),
    }
}

fn measure_section(p: &Published) -> String {
    let mut md = String::from(
        "Both of the paper's detectors re-run over the same kept episodes, the base arm's failed \
         rollouts of round 0 (its evaluation's and its collection's, every replicate): the per-chunk \
         one PIP runs on and the per-prediction one of the paper's real-robot setting.\n\n",
    );
    let mut rows = vec![vec![
        "measure".to_owned(),
        "epsilon".into(),
        "T".into(),
        "failures idle".into(),
        "idle steps".into(),
    ]];
    match &p.idle_measures {
        Some(m) => {
            for t in &m.tallies {
                rows.push(vec![
                    measure_name(&t.measure),
                    format!("{}", t.epsilon),
                    t.t.to_string(),
                    format!(
                        "{} of {} ({})",
                        t.episodes_idle,
                        m.episodes,
                        pct_of(t.episodes_idle, m.episodes)
                    ),
                    format!("{} of {} ({})", t.idle_steps, m.steps, pct_of(t.idle_steps, m.steps)),
                ]);
            }
            md += &markdown_table(&rows);
            md += &format!(
                "\nIdle under both: {}, under one only: {}, under neither: {}. The live detector (the \
                 spec's, in the files) flagged {} of these {}.\n",
                m.both, m.one, m.neither, m.recorded_idle, m.episodes
            );
        }
        None => {
            for (measure, epsilon, t) in COMPARED {
                rows.push(vec![
                    measure_name(&measure),
                    format!("{epsilon}"),
                    t.to_string(),
                    "-".into(),
                    "-".into(),
                ]);
            }
            md += &markdown_table(&rows);
            md += "\nNo kept base failures to run them over yet.\n";
        }
    }
    md
}

fn pct_of(part: u64, of: u64) -> String {
    if of == 0 { "-".into() } else { pct(part as f64 / of as f64) }
}

fn line_text(p: &Published, name: &str, round: u32) -> String {
    match arm_line(&p.results, name, round) {
        Some(l) => {
            let each: Vec<String> = l.replicate_rates.iter().map(|x| pct(*x)).collect();
            format!("{} {} of {} ({})", pct(l.rate), interval(l.interval), l.episodes, each.join(" / "))
        }
        None => "-".into(),
    }
}

/// The difference of `name` to base in `round`, with how many replicates agree.
fn gain(p: &Published, name: &str, round: u32) -> (String, Verdict) {
    match arm_line(&p.results, name, round) {
        Some(l) if l.vs_first.as_ref().is_some_and(|p| p.trials > 0) => {
            let n = l.replicate_rates.len();
            let text = format!(
                "{}; replicates above/below 0: {}/{} of {n}",
                points(l.vs_first.as_ref()),
                l.above,
                l.below
            );
            (text, Verdict::positive(l.vs_first.map(|p| p.interval)))
        }
        _ => ("-".into(), Verdict::Missing),
    }
}

fn idle_share(p: &Published, name: &str) -> (String, Option<f64>) {
    let (idle, failures) = failures_idle(&p.results, name);
    match share(idle, failures, p.results.confidence) {
        Some((s, i)) => (format!("{} {} ({idle} of {failures})", pct(s), interval(i)), Some(s)),
        None => ("-".into(), None),
    }
}

/// A [`Parting`]'s cells: trials, perturbed, first idle, the failing run's rewards.
fn parting(p: &Parting) -> [String; 4] {
    let rewards: Vec<String> = p
        .failed_max_reward
        .iter()
        .enumerate()
        .filter(|(_, n)| **n > 0)
        .map(|(r, n)| format!("{r}: {n}"))
        .collect();
    [
        p.trials.to_string(),
        format!("{} ({})", p.perturbed, pct_of(p.perturbed, p.trials)),
        p.first_idle_median.map_or("-".into(), |s| s.to_string()),
        if rewards.is_empty() { "-".into() } else { rewards.join(", ") },
    ]
}

fn claims_of(p: &Published) -> Vec<(String, Verdict)> {
    let r = &p.results;
    let last = last_round(r);
    let mut out = vec![gain(p, arms::PIP, 0)];
    let (text, base_share) = idle_share(p, arms::BASE);
    out.push((
        text,
        base_share.map_or(Verdict::Missing, |s| if s > 0.5 { Verdict::Agrees } else { Verdict::Disagrees }),
    ));
    let (text, filtered_share) = idle_share(p, arms::PAUSE_FILTERED);
    let lower = match (filtered_share, base_share) {
        (Some(f), Some(b)) if f < b => Verdict::Agrees,
        (Some(f), Some(b)) if f > b => Verdict::Disagrees,
        (Some(_), Some(_)) => Verdict::Unsettled,
        _ => Verdict::Missing,
    };
    out.push((text, lower));
    let v = variance(r, arms::BASE);
    let (lower_in, n) = v.idle_lower();
    let text = match v.mean() {
        Some((i, a)) => {
            format!("{} vs {} (idle lower in {lower_in} of {n} replicates)", sci(Some(i)), sci(Some(a)))
        }
        None => "-".into(),
    };
    out.push((text, Verdict::of_draws(lower_in, n)));
    let joints = v.over(|c| !p.is_gripper_at(c));
    out.push(match joints {
        Some((i, a)) => (
            format!("{} vs {}", sci(Some(i)), sci(Some(a))),
            if i < a { Verdict::Agrees } else { Verdict::Disagrees },
        ),
        None => ("-".into(), Verdict::Missing),
    });
    let (text, verdict) = gain(p, arms::PAUSE_FILTERED, 0);
    let verdict = match verdict {
        Verdict::Agrees => Verdict::Disagrees,
        Verdict::Disagrees => Verdict::Agrees,
        other => other,
    };
    out.push((text, verdict));
    let (text, verdict) = if last >= 1 { gain(p, arms::PIP, last) } else { ("-".into(), Verdict::Missing) };
    out.push((format!("round {last}: {text}"), verdict));
    let pmpo = p.comparisons.iter().find(|c| c.round == last && last >= 1).and_then(|c| c.paired.as_ref());
    out.push((format!("round {last}: {}", points(pmpo)), Verdict::positive(pmpo.map(|p| p.interval))));
    out
}

const CLAIMS_LIST: [(&str, &str); 8] = [
    ("PIP's gain over base, round 0 (points)", "+4.4 on average over the ALOHA tasks (Fig. 3)"),
    ("Base failures that idle", "84.9% (Table I, PAC)"),
    ("Pause-filtered failures that idle (lower than base)", "3.5% (Table I, Filter + High OL)"),
    ("Base action variance, idle vs non-idle", "3.8e-4 vs 2.3e-3 (Table II)"),
    ("The same, joints only (grippers left out)", "- (not reported)"),
    (
        "Pause-filtered vs base, round 0 (points; the paper: filtering costs success)",
        "below base and PIP (Fig. 3)",
    ),
    ("PIP + PMPO vs base after the last round (points)", "PIP + PMPO consistently above base (Fig. 6)"),
    (
        "PIP + PMPO vs PIP + BC after the last round (points)",
        "PIP + PMPO above the variant without preferences (Fig. 6)",
    ),
];

/// `docs/results/claims.md`. The claims in the order of [`CLAIMS_LIST`], each read
/// off a task by `claims_of`.
pub fn claims(tasks: &[Published]) -> String {
    let mut md = format!(
        "# The paper's claims beside ours\n\n\
         Written by `flywheel publish` from the records in this directory (`TASK/published.json`), \
         which [`README.md`](README.md) shows in full with the commands and builds that made them. \
         Intervals are at the spec's confidence (90%); differences are in points, paired on the same \
         trials, pooled over the replicates. {} A verdict reads the sign of our interval against the \
         paper's claim: *agrees*, *disagrees*, or *unsettled* when the interval holds 0 or the \
         replicates split. Why we disagree where we do: [`discussion.md`](discussion.md).\n\n\
         ## Summary\n\n",
        paired_note(tasks.iter().map(|p| (p.results.task.as_str(), p.results.paired_interval)))
    );
    let per_task: Vec<Vec<(String, Verdict)>> = tasks.iter().map(claims_of).collect();
    let mut header = vec!["claim".to_owned(), "paper".into()];
    for p in tasks {
        header.push(p.results.task.clone());
    }
    let mut rows = vec![header];
    for (i, (what, paper)) in CLAIMS_LIST.iter().enumerate() {
        let mut row = vec![(*what).to_owned(), (*paper).to_owned()];
        row.extend(per_task.iter().map(|t| format!("{}: **{}**", t[i].0, t[i].1.text())));
        rows.push(row);
    }
    md += &markdown_table(&rows);
    md += &confirmed_claims(tasks);

    md += "\n## PIP's gain over base\n\n";
    md += "Round 0, every strategy against base on the same trials:\n\n";
    let mut rows =
        vec![vec!["task".to_owned(), "arm".into(), "success (per replicate)".into(), "vs base".into()]];
    for p in tasks {
        for name in arms::ALL {
            let (gain, _) = gain(p, name, 0);
            rows.push(vec![p.results.task.clone(), name.to_owned(), line_text(p, name, 0), gain]);
        }
    }
    md += &markdown_table(&rows);

    md += "\n## Where PIP and base part\n\n";
    md += "The paired trials only one of the two succeeded in, every round, pooled over the \
           replicates. Both runs of a trial are the same episode until PIP's first perturbation, so \
           a trial PIP lost after perturbing is one its perturbation changed; the step is where that \
           run's first idle segment began (median), and the highest reward is the failing run's \
           (the task's stage, counted per reward):\n\n";
    let mut rows = vec![vec![
        "task".to_owned(),
        "round".into(),
        "pairs".into(),
        "only base succeeds".into(),
        "PIP perturbed in them".into(),
        "first idle (median step)".into(),
        "PIP's highest reward".into(),
        "only PIP succeeds".into(),
        "PIP perturbed in them".into(),
        "first idle (median step)".into(),
        "base's highest reward".into(),
    ]];
    for p in tasks {
        for round in 0..=last_round(&p.results) {
            let mut row = vec![p.results.task.clone(), round.to_string()];
            match p.splits.iter().find(|s| s.round == round) {
                Some(s) => {
                    row.push(s.pairs.to_string());
                    row.extend(parting(&s.lost));
                    row.extend(parting(&s.won));
                }
                None => row.extend(std::iter::repeat_n("-".to_owned(), 9)),
            }
            rows.push(row);
        }
    }
    md += &markdown_table(&rows);

    md += "\n## Failures that idle\n\n";
    md += "The share of round-0 failures with at least one idle segment under the spec's detector, \
           pooled over the replicates, with its Wilson interval:\n\n";
    let mut rows = vec![vec!["task".to_owned(), "arm".into(), "failures that idle".into()]];
    for p in tasks {
        for name in arms::ALL {
            rows.push(vec![p.results.task.clone(), name.to_owned(), idle_share(p, name).0]);
        }
    }
    md += &markdown_table(&rows);

    md += "\n## Action variance at idle and non-idle states\n\n";
    md += "Per replicate of the base policy and of the pause-filtered one, round 0; the per-coordinate \
           breakdown is in README.md:\n\n";
    let mut rows = vec![vec![
        "task".to_owned(),
        "arm".into(),
        "idle, non-idle per replicate".into(),
        "joints only".into(),
        "grippers only".into(),
    ]];
    for p in tasks {
        for name in [arms::BASE, arms::PAUSE_FILTERED] {
            let v = variance(&p.results, name);
            let each: Vec<String> =
                v.replicates.iter().map(|(i, a)| format!("{} / {}", sci(Some(*i)), sci(Some(*a)))).collect();
            let pair = |x: Option<(f64, f64)>| {
                x.map_or("-".into(), |(i, a)| format!("{} / {}", sci(Some(i)), sci(Some(a))))
            };
            rows.push(vec![
                p.results.task.clone(),
                name.to_owned(),
                if each.is_empty() { "-".into() } else { each.join("; ") },
                pair(v.over(|c| !p.is_gripper_at(c))),
                pair(v.over(|c| p.is_gripper_at(c))),
            ]);
        }
    }
    md += &markdown_table(&rows);

    md += "\n## The pause-filtered baseline\n\n";
    md += "Trained on demonstrations with small actions dropped, run with an open loop of 40 (the \
           paper's Filter + High OL), against base in round 0 (PIP's row is in the first table):\n\n";
    let mut rows =
        vec![vec!["task".to_owned(), "pause-filtered".into(), "vs base".into(), "failures that idle".into()]];
    for p in tasks {
        rows.push(vec![
            p.results.task.clone(),
            line_text(p, arms::PAUSE_FILTERED, 0),
            gain(p, arms::PAUSE_FILTERED, 0).0,
            idle_share(p, arms::PAUSE_FILTERED).0,
        ]);
    }
    md += &markdown_table(&rows);

    md += "\n## PIP + PMPO against BC over the rounds\n\n";
    md += "Each round fine-tunes each improving arm on the rollouts it collected: base with BC on its \
           successes, pip with PMPO (alpha 0.9, beta 0.3), pip-bc with BC on PIP's successes. Each \
           round's evaluation is paired with base in the same round, and PMPO with BC directly:\n\n";
    let mut rows = vec![vec![
        "task".to_owned(),
        "round".into(),
        "base (BC)".into(),
        "pip (PIP + PMPO)".into(),
        "pip-bc (PIP + BC)".into(),
        "PIP + PMPO vs base".into(),
        "PIP + PMPO vs PIP + BC".into(),
    ]];
    for p in tasks {
        let last = last_round(&p.results);
        for round in 0..=last {
            let direct = p.comparisons.iter().find(|c| c.round == round).and_then(|c| c.paired.as_ref());
            rows.push(vec![
                p.results.task.clone(),
                round.to_string(),
                line_text(p, arms::BASE, round),
                line_text(p, arms::PIP, round),
                line_text(p, arms::PIP_BC, round),
                gain(p, arms::PIP, round).0,
                points(direct),
            ]);
        }
    }
    md += &markdown_table(&rows);

    md += "\n## Per-prediction and per-chunk idle measures\n\n";
    md += "Both detectors over the same kept failures of the base arm in round 0, evaluation and \
           collection (README.md has each task's table):\n\n";
    let mut rows = vec![vec![
        "task".to_owned(),
        "failures examined".into(),
        "idle per chunk".into(),
        "idle per prediction".into(),
        "both".into(),
        "one only".into(),
        "neither".into(),
    ]];
    for p in tasks {
        let row = match &p.idle_measures {
            Some(m) => {
                let at = |i: usize| {
                    m.tallies.get(i).map_or("-".into(), |t| {
                        format!("{} ({})", t.episodes_idle, pct_of(t.episodes_idle, m.episodes))
                    })
                };
                vec![
                    m.episodes.to_string(),
                    at(0),
                    at(1),
                    m.both.to_string(),
                    m.one.to_string(),
                    m.neither.to_string(),
                ]
            }
            None => vec!["0".into(), "-".into(), "-".into(), "-".into(), "-".into(), "-".into()],
        };
        rows.push([vec![p.results.task.clone()], row].concat());
    }
    md += &markdown_table(&rows);
    md
}

#[cfg(test)]
mod tests;

/// `OUT/regime/README.md`: every published sweep (its record), each with the commands
/// that made it, when and where, its table of points and its figure.
pub fn sweeps_page(records: &[flywheel_core::published::sweep::SweepRecord]) -> String {
    let mut out = format!(
        "# The regime study: where does exploiting idling pay off?\n\n\
         Written by `flywheel publish` from the records beside this page (`NAME.json`), one\n\
         section per sweep. Each point is an experiment of its own on the same trials; every\n\
         point that ran is listed, finished or not. PIP and pause-filtered are paired with\n\
         base on the trials both counted (McNemar's exact p); base failures that idle use the\n\
         spec's detector. The last column is PIP's claim checked on fresh trials (`flywheel\n\
         confirm POINT`: confirmed, not confirmed or reversed), \"-\" where the point was not\n\
         confirmed. A sweep can be run and published in parts (`flywheel run --points`); the\n\
         wall time counts the time some point ran. The discussion is in\n\
         [../discussion.md](../discussion.md).\n\n{}\n",
        paired_note(records.iter().map(|r| {
            let kind = if r.points.iter().any(|p| p.paired_interval == PairedInterval::Wald) {
                PairedInterval::Wald
            } else {
                PairedInterval::Newcombe
            };
            (r.sweep.as_str(), kind)
        }))
    );
    for r in records {
        let (wall, slots) = r.times(r.published_unix_ms);
        let done = r.lines.iter().filter(|l| l.state == "done").count();
        out += &format!("\n## {} ({})\n\n", r.sweep, r.task);
        out += &format!(
            "```sh\nflywheel run {spec}\nflywheel publish {name} --spec {spec}\n```\n\n",
            spec = r.spec,
            name = r.sweep
        );
        out += &format!(
            "{done} of {} points done; {:.0} min of wall time, {:.0} min of slot time in episodes; published {} by {} on {}.\n\n",
            r.lines.len(),
            wall / 60.0,
            slots / 60.0,
            utc(r.published_unix_ms),
            r.published_by,
            r.machine
        );
        out += &markdown_table(&flywheel_core::published::sweep::cells(&r.lines, r.confidence));
        for figure in &r.figures {
            if figure.ends_with(".svg") {
                out += &format!("\n![PIP's gain against the share of base failures that idle]({figure})\n");
            }
        }
    }
    out
}
