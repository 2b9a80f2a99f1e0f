//! Bounded mutation tests of the two parsers that read untrusted input: experiment
//! specs and MCAP episodes. Each valid input is mutated thousands of times (bytes
//! flipped, inserted, deleted, lines duplicated, numbers replaced by extreme values),
//! by `flywheel_core::rng` from fixed seeds, so a failure replays exactly. No mutant
//! may panic or abort (an abort ends the whole test binary), and every error names
//! the file.

use std::path::Path;

use flywheel_core::rng::Rng;
use worker::policy::Policy;
use worker::rollout::{RolloutConfig, rollout};
use worker::tasks::make_task;

const EXTREMES: [&str; 10] =
    ["4294967295", "18446744073709551615", "-1", "0", "1e308", "-1e308", "nan", "inf", "\"\"", "[]"];

fn below(rng: &mut Rng, n: usize) -> usize {
    (rng.next_u64() % n.max(1) as u64) as usize
}

/// One random edit of `bytes`.
fn mutate(bytes: &mut Vec<u8>, rng: &mut Rng) {
    let at = below(rng, bytes.len());
    match below(rng, 6) {
        0 if !bytes.is_empty() => bytes[at] ^= 1 << below(rng, 8),
        1 => bytes.insert(at.min(bytes.len()), rng.next_u64() as u8),
        2 if !bytes.is_empty() => {
            let end = (at + 1 + below(rng, 16)).min(bytes.len());
            bytes.drain(at..end);
        }
        3 => bytes.truncate(at),
        4 => {
            // Duplicate the line around `at`.
            let start = bytes[..at].iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            let end = bytes[at..].iter().position(|&b| b == b'\n').map_or(bytes.len(), |i| at + i + 1);
            let line = bytes[start..end].to_vec();
            bytes.splice(start..start, line);
        }
        _ => {
            // Replace the number starting at or after `at` by an extreme value.
            if let Some(i) = bytes[at..].iter().position(u8::is_ascii_digit) {
                let start = at + i;
                let len = bytes[start..].iter().take_while(|b| b.is_ascii_digit() || **b == b'.').count();
                let value = EXTREMES[below(rng, EXTREMES.len())].as_bytes().to_vec();
                bytes.splice(start..start + len, value);
            }
        }
    }
}

/// Applies 1 to 4 edits, `n` times, from seed `seed`, and hands each mutant to `check`.
fn mutants(original: &[u8], seed: u64, n: usize, mut check: impl FnMut(&[u8])) {
    let mut rng = Rng::new(seed);
    for _ in 0..n {
        let mut bytes = original.to_vec();
        for _ in 0..1 + below(&mut rng, 4) {
            mutate(&mut bytes, &mut rng);
        }
        check(&bytes);
    }
}

#[test]
fn mutated_specs_never_panic_and_name_the_file() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // Every spec in experiments/ (the folder also holds the policies they name).
    let mut files: Vec<_> = std::fs::read_dir(root.join("experiments"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.push(root.join("tests/fixtures/specs/base.toml"));
    files.sort();
    for (k, path) in files.iter().enumerate() {
        let text = std::fs::read(path).unwrap();
        mutants(&text, 100 + k as u64, 1500, |bytes| {
            let text = String::from_utf8_lossy(bytes);
            let name = "mutant.toml";
            let parsed = std::panic::catch_unwind(|| flywheel_core::spec::parse(name, &text));
            match parsed {
                Err(_) => panic!("{}: a mutant panicked the parser:\n{text}", path.display()),
                Ok(Err(e)) => assert!(e.to_string().starts_with("mutant.toml:"), "{e}"),
                // A mutant that still parses is checked like any spec; planning it
                // must stay bounded too.
                Ok(Ok(spec)) => {
                    assert!(spec.check().is_ok());
                    assert!(spec.stages().len() < 1_000_000);
                }
            }
        });
    }
}

#[test]
fn mutated_episodes_never_panic_and_name_the_file() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/scripted-policy");
    let policy = Policy::load(&fixture).unwrap();
    let mut task = make_task("peg-slot", None).unwrap();
    let config = RolloutConfig { max_steps: Some(12), ..RolloutConfig::open_loop(5) };
    let episode = rollout(task.as_mut(), &policy, 4, &config).unwrap();
    let mut bytes = std::io::Cursor::new(Vec::new());
    worker::episode_file::write_to(&mut bytes, Path::new("original.mcap"), &episode).unwrap();
    let original = bytes.into_inner();
    let mut read = 0;
    mutants(&original, 7, 3000, |bytes| {
        let name = Path::new("mutant.mcap");
        match std::panic::catch_unwind(|| worker::episode_file::read_from(bytes, name)) {
            Err(_) => panic!("a mutant panicked the MCAP reader ({} bytes)", bytes.len()),
            Ok(Err(e)) => assert!(e.to_string().starts_with("mutant.mcap:"), "{e}"),
            Ok(Ok(e)) => {
                assert_eq!(e.steps.len(), e.meta.steps as usize);
                read += 1;
            }
        }
    });
    eprintln!("{read} of 3000 mutants still read as episodes");
}
