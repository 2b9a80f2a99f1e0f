//! `flywheel report`: an experiment's figures (paper Figs. 3, 5-6 and 2) as SVG and
//! PNG, and a Markdown summary with the result table, from a coordinator (or the
//! local database).

use std::path::{Path, PathBuf};

use anyhow::Context;
use flywheel_core::results::{EpisodeRef, Results, render};
use flywheel_report::Trace;

/// The kept round-0 episodes worth drawing, `per_arm` per arm: perturbed successes
/// first (a perturbation that got the policy unstuck; with `keep = "failures"` only
/// collection episodes have them), then failures that idled.
fn chosen(episodes: &[EpisodeRef], arms: usize, per_arm: usize) -> Vec<&EpisodeRef> {
    let mut picked = Vec::new();
    for arm in 0..arms as u32 {
        let mut mine: Vec<&EpisodeRef> =
            episodes.iter().filter(|e| e.arm == arm && e.round == 0 && e.artifact.is_some()).collect();
        mine.retain(|e| e.idle_segments > 0 || e.perturbations > 0);
        mine.sort_by_key(|e| (!(e.success && e.perturbations > 0), e.success, e.trial));
        picked.extend(mine.into_iter().take(per_arm));
    }
    picked
}

/// The files a figure wrote; without a font for its PNG, its SVG alone (once warned).
fn kept(figure: flywheel_report::Result<Vec<PathBuf>>, warned: &mut bool) -> anyhow::Result<Vec<PathBuf>> {
    match figure {
        Ok(files) => Ok(files),
        Err(flywheel_report::Error::Font { svg, problem, .. }) => {
            if !std::mem::replace(warned, true) {
                eprintln!("report: {problem}: writing SVG figures only");
            }
            Ok(vec![svg])
        }
        Err(e) => Err(e.into()),
    }
}

/// The figures drawn from the result table alone into `out`: Fig. 3 (success with
/// intervals) and, with rounds, Fig. 5 (each round against the previous one).
pub fn result_figures(results: &Results, out: &Path, warned: &mut bool) -> anyhow::Result<Vec<PathBuf>> {
    let figures = flywheel_report::ExperimentFigures::of(results);
    let mut files = kept(figures.success(&out.join("fig3-success")), warned)?;
    if figures.has_rounds() {
        files.extend(kept(figures.rounds(&out.join("fig5-rounds")), warned)?);
    }
    Ok(files)
}

/// The report's Markdown summary of `results`: the result table, notes on its
/// intervals, and its `files`' figures (paths relative to `out`, the report's folder).
/// A function of the results and the figure list alone, so that `flywheel pages` writes
/// it again from a published record.
pub fn summary_page(results: &Results, files: &[PathBuf], out: &Path) -> anyhow::Result<String> {
    let table = render(results, "table").map_err(anyhow::Error::msg)?;
    let notes = vec![
        format!("Experiment `{}`, {}.", results.experiment_id, results.state),
        format!(
            "Success rates with {:.0}% {:?} intervals; differences paired on the same trial seeds ({} \
             intervals, McNemar p).",
            100.0 * results.confidence,
            results.interval,
            results.paired_interval.name()
        ),
        "Fig. 2 panels: l2 norm of the change in joint positions per step; shaded: idle segments found by the \
         rollout's detector; marks: perturbed steps."
            .to_owned(),
    ];
    Ok(flywheel_report::markdown(&format!("{} ({})", results.name, results.task), &table, &notes, files, out))
}

/// Writes the report of `results` into `out`, drawing Fig. 2 from the kept ones of
/// its `episodes` (fetched through `workers`); returns the files written.
pub async fn write(
    workers: &mut client::Worker,
    results: &Results,
    episodes: &[EpisodeRef],
    out: &Path,
    per_arm: usize,
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out)
        .with_context(|| format!("{}: cannot create the report directory", out.display()))?;
    let mut warned = false;
    let mut files = result_figures(results, out, &mut warned)?;
    let arms: Vec<String> = results.rows.iter().filter(|r| r.round == 0).map(|r| r.name.clone()).collect();
    for e in chosen(episodes, arms.len(), per_arm) {
        let hash = e.artifact.as_deref().expect("chosen episodes are kept");
        let bytes = client::fetch(workers, hash).await.map_err(anyhow::Error::msg)?;
        let episode = worker::episode_file::read_from(&bytes, Path::new(hash))?;
        let arm = &arms[e.arm as usize];
        // Trials past the evaluation's were collected for a fine-tune (all kept).
        let phase = if e.trial >= results.trials_per_arm { "collection trial" } else { "trial" };
        let label = format!(
            "{arm}, {phase} {}: {} idle segments, {} perturbations",
            e.trial, e.idle_segments, e.perturbations
        );
        let stem = out.join(format!("fig2-{arm}-trial{}", e.trial));
        let figure = flywheel_report::joint_motion(&Trace { label, episode: &episode }, None, &stem);
        files.extend(kept(figure, &mut warned)?);
    }
    let summary = out.join("README.md");
    let text = summary_page(results, &files, out)?;
    std::fs::write(&summary, text)
        .with_context(|| format!("{}: cannot write the summary", summary.display()))?;
    files.push(summary);
    Ok(files)
}
