//! Confirmation end to end, through the real `flywheel run` and `flywheel confirm` on
//! the embedded coordinator: a spec with `[confirm]` ends with its policies run again
//! on fresh trials, where PIP's gain on the shipped policy holds and a twin of base
//! (the same policy and strategy) claims nothing; a second confirmation draws new
//! start states; a variant run on the same evaluation trials is counted as a search.

use std::path::{Path, PathBuf};
use std::process::Command;

use flywheel_core::confirm::{self, ClaimKind, Verdict};
use flywheel_core::job::trial_seed;
use flywheel_core::results::Results;

use crate::pipeline::{episodes, results_of, run};
use crate::support::flywheel_bin;

fn policy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("experiments/policies/peg-slot-bc")
}

/// base, its twin, and PIP at sigma 0.9 (the quickstart's: +10.8 [+8.4, +13.2] over
/// base on 500 fresh trials, README) on 50 trials, confirmed on 120.
fn spec_text(name: &str, sigma: f64, confirm: bool) -> String {
    format!(
        r#"
name = "{name}"
task = "peg-slot"
seed = 17
trials = 50
batch = 10

[policies]
bc = "{}"
{}
[[arms]]
name = "base"
policy = "bc"
strategy = {{ name = "base" }}

[[arms]]
name = "twin"
policy = "bc"
strategy = {{ name = "base" }}

[[arms]]
name = "pip"
policy = "bc"
strategy = {{ name = "pip", sigma = {sigma} }}
"#,
        policy().display(),
        if confirm { "\n[confirm]\ntrials = 120\n" } else { "" }
    )
}

fn flywheel(data: &Path, args: &[&str]) -> std::process::Output {
    Command::new(flywheel_bin()).arg("--data-dir").arg(data).args(args).output().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_true_gain_is_confirmed_and_a_second_confirmation_draws_new_trials() {
    let dir = tempfile::tempdir().unwrap();
    let spec = dir.path().join("confirmed.toml");
    std::fs::write(&spec, spec_text("confirmed", 0.9, true)).unwrap();
    let data = dir.path().join("data");
    let r = results_of(&run(&data, &spec, &[]));
    assert_eq!(r.searched_before, Some(0));
    let [c] = &r.confirmations[..] else { panic!("one confirmation: {:?}", r.confirmations) };
    assert_eq!((c.index, c.seed, c.trials, c.state.as_str()), (0, confirm::seed(0), 120, "done"));
    let [twin, pip] = &c.claims[..] else { panic!("two claims: {:?}", c.claims) };
    assert_eq!((twin.label.as_str(), twin.kind), ("twin r0 vs base r0", ClaimKind::VsFirst));
    // The same policy and strategy: the same episodes, so no difference anywhere.
    assert_eq!(twin.exploratory.difference, 0.0);
    assert_eq!(twin.confirmation.as_ref().unwrap().difference, 0.0);
    assert_eq!(twin.verdict, Verdict::NotConfirmed);
    assert_eq!(pip.label, "pip r0 vs base r0");
    let fresh = pip.confirmation.as_ref().unwrap();
    assert_eq!(fresh.trials, 120);
    assert!(pip.exploratory.difference > 0.0, "{pip:?}");
    assert_eq!(pip.verdict, Verdict::Confirmed, "{pip:?}");

    // The confirmation ran on its own seed: none of its start states is an evaluation's.
    let explored: Vec<u64> = episodes(&data, &r.experiment_id).await.iter().map(|e| e.metrics.seed).collect();
    let confirmed = episodes(&data, &c.experiment_id).await;
    assert_eq!(confirmed.len(), 3 * 120);
    for e in &confirmed {
        assert_eq!(e.metrics.seed, trial_seed(c.seed, e.trial));
        assert!(!explored.contains(&e.metrics.seed));
    }

    // The table says it; the same command again finds the same confirmation.
    let out = flywheel(&data, &["results", &r.experiment_id]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("confirmation 0 (") && text.contains("1 of 2 claims confirmed"), "{text}");
    let again = results_of(&run(&data, &spec, &[]));
    assert_eq!(again.confirmations.len(), 1);

    // A second confirmation: the next seed, new start states, both listed.
    let out =
        flywheel(&data, &["confirm", &r.experiment_id, "--trials", "30", "--slots", "2", "--format", "json"]);
    assert!(out.status.success(), "flywheel confirm: {}", String::from_utf8_lossy(&out.stderr));
    let second: Results = serde_json::from_slice(&out.stdout).unwrap();
    let [_, c1] = &second.confirmations[..] else { panic!("{:?}", second.confirmations) };
    assert_eq!((c1.index, c1.seed, c1.trials, c1.state.as_str()), (1, confirm::seed(1), 30, "done"));

    // A confirmation is not confirmed again, and says which experiment to confirm.
    let out = flywheel(&data, &["confirm", &c.experiment_id, "--trials", "10"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("is a confirmation") && err.contains(&r.experiment_id[..12]), "{err}");

    // A variant on the same evaluation trials (another sigma) is a search of size 1.
    let variant = dir.path().join("variant.toml");
    std::fs::write(&variant, spec_text("variant", 0.6, false)).unwrap();
    let v = results_of(&run(&data, &variant, &[]));
    assert_eq!(v.searched_before, Some(1));
    assert!(v.confirmations.is_empty());
    let out = flywheel(&data, &["results", &v.experiment_id]);
    assert!(
        String::from_utf8_lossy(&out.stdout)
            .contains("searched: 1 earlier experiment ran on these evaluation trials")
    );
}
