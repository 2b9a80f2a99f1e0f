//! Sweeps: a spec's `[sweep]` table of dotted spec keys to lists of values, expanded
//! into one experiment spec per point (Hydra's multirun, Ray Tune's grid search).
//!
//! ```toml
//! [sweep]
//! mode = "grid"                           # or "zip": the lists paired, all one length
//! "demos.pauses.max_steps" = [60, 400]
//! max_steps = [500, 2500]
//! "arms.1.strategy.sigma" = [0.9, 0.5]    # an array element by its 0-based index
//! ```
//!
//! Each point is the spec with those values written in, named `NAME-pK`, checked as
//! any spec is, and carrying [`SweepPoint`] (which values it has); it is an experiment
//! of its own (its own id, resumed and stopped alone). Points share work through the
//! stage cache, which keys on each stage's payload: points that differ only in how
//! they evaluate record the same demonstrations and train the same policies once.
//!
//! In a grid the first key written varies slowest. The spec without its `[sweep]` must
//! be a valid spec itself; an error in a point names the sweep entry (its position,
//! the value) that makes it.

use std::collections::BTreeMap;
use std::ops::Range;

use serde::{Deserialize, Serialize};
use toml::Spanned;

use super::{Spec, SpecError, line_col, parse_text};

/// The most points a sweep may expand to.
pub const MAX_POINTS: usize = 1_000;

/// How a sweep's lists combine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Every combination (the cartesian product), the first key slowest.
    #[default]
    Grid,
    /// The i-th value of every list together: the lists have one length.
    Zip,
}

/// Which point of which sweep an experiment is (in its spec, so in its id).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SweepPoint {
    /// The sweep's name: the spec's `name` as written.
    pub sweep: String,
    /// 0-based, in expansion order.
    pub index: u32,
    /// Points in the sweep.
    pub points: u32,
    /// The swept keys, as written, with this point's value of each as TOML.
    pub values: Vec<(String, String)>,
}

impl SweepPoint {
    /// `key = value, ...` of this point.
    pub fn describe(&self) -> String {
        self.values.iter().map(|(k, v)| format!("{k} = {v}")).collect::<Vec<_>>().join(", ")
    }
}

/// One `key = [values]` of `[sweep]` as written.
#[derive(Debug, Clone)]
struct Entry {
    key: String,
    span: Range<usize>,
    values: Vec<toml::Value>,
}

/// Only the `[sweep]` table, with positions; every other key is left to the spec parser.
#[derive(Debug, Deserialize)]
struct SweepDoc {
    #[serde(default)]
    sweep: Option<Spanned<BTreeMap<Spanned<String>, Spanned<toml::Value>>>>,
}

/// Parses a spec that may hold a `[sweep]`: its points, in order (one spec, the spec
/// itself, without a sweep).
pub fn parse_points(origin: &str, text: &str) -> Result<Vec<Spec>, SpecError> {
    let err_at = |span: Range<usize>, message: String| {
        let (line, column) = line_col(text, span.start);
        SpecError { origin: origin.to_owned(), line, column, message }
    };
    let doc: SweepDoc = match toml::from_str(text) {
        Ok(doc) => doc,
        // A TOML error: the spec parser says it with the key.
        Err(_) => return parse_text(origin, text, false).map(|spec| vec![spec]),
    };
    let Some(sweep) = doc.sweep else { return parse_text(origin, text, false).map(|spec| vec![spec]) };
    let base = parse_text(origin, text, true)?;
    let table_span = sweep.span();
    let mut mode = Mode::Grid;
    let mut entries = Vec::new();
    let mut written: Vec<_> = sweep.into_inner().into_iter().collect();
    written.sort_by_key(|(k, _)| k.span().start);
    for (key, value) in written {
        let span = key.span();
        let (key, value) = (key.into_inner(), value.into_inner());
        if key == "mode" {
            mode = Mode::deserialize(value.clone()).map_err(|_| {
                err_at(span.clone(), format!("sweep.mode = {value}: expected \"grid\" or \"zip\""))
            })?;
            continue;
        }
        if key == "name" || key.starts_with("sweep") {
            return Err(err_at(span, format!("sweep: `{key}` cannot be swept: each point is named NAME-pK")));
        }
        let toml::Value::Array(values) = value else {
            return Err(err_at(span, format!("sweep.\"{key}\" = {value}: expected a list of values")));
        };
        if values.is_empty() {
            return Err(err_at(span, format!("sweep.\"{key}\" is an empty list: give at least one value")));
        }
        entries.push(Entry { key, span, values });
    }
    if entries.is_empty() {
        return Err(err_at(table_span, "[sweep] names no key: add `\"KEY\" = [values]`".to_owned()));
    }
    let combinations = combine(mode, &entries.iter().map(|e| e.values.len()).collect::<Vec<_>>())
        .map_err(|message| err_at(table_span.clone(), message))?;
    let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| err_at(0..0, e.to_string()))?;
    table.remove("sweep");
    let n = combinations.len() as u32;
    let mut points = Vec::with_capacity(combinations.len());
    for (index, choice) in combinations.iter().enumerate() {
        let assign = |table: &mut toml::Table, which: &[usize]| -> Result<(), SpecError> {
            for &e in which {
                let entry = &entries[e];
                set(table, &entry.key, entry.values[choice[e]].clone()).map_err(|message| {
                    err_at(entry.span.clone(), format!("sweep entry {} `{}`: {message}", e + 1, entry.key))
                })?;
            }
            Ok(())
        };
        let at = SweepPoint {
            sweep: base.name.clone(),
            index: index as u32,
            points: n,
            values: entries
                .iter()
                .zip(choice)
                .map(|(e, &c)| (e.key.clone(), e.values[c].to_string()))
                .collect(),
        };
        let mut point = table.clone();
        assign(&mut point, &(0..entries.len()).collect::<Vec<_>>())?;
        point.insert("name".into(), toml::Value::String(format!("{}-p{index}", base.name)));
        let parsed = toml::to_string(&point)
            .map_err(|e| e.to_string())
            .and_then(|point_text| parse_text(origin, &point_text, false).map_err(|e| e.message));
        let mut spec = match parsed {
            Ok(spec) => spec,
            Err(message) => {
                // The first entry that breaks the spec on its own is named; a point that
                // only the combination breaks is named by all its values.
                let culprit = (0..entries.len()).find(|&e| {
                    let mut alone = table.clone();
                    assign(&mut alone, &[e]).is_ok()
                        && toml::to_string(&alone).is_ok_and(|t| parse_text(origin, &t, false).is_err())
                });
                return Err(match culprit {
                    Some(e) => {
                        let entry = &entries[e];
                        err_at(
                            entry.span.clone(),
                            format!(
                                "sweep entry {} `{}`, value {} of {} ({}): {message}",
                                e + 1,
                                entry.key,
                                choice[e] + 1,
                                entry.values.len(),
                                entry.values[choice[e]]
                            ),
                        )
                    }
                    None => err_at(table_span, format!("sweep point {index} ({}): {message}", at.describe())),
                });
            }
        };
        spec.sweep = Some(at);
        points.push(spec);
    }
    Ok(points)
}

/// The points of `points` (a spec's, from [`parse_points`]) whose indices are in
/// `wanted`, in point order: a part of a sweep, run or submitted with the ids it has
/// in the whole sweep. An index the sweep does not have, or a spec that is no sweep,
/// is an error that names it.
pub fn select_points(points: Vec<Spec>, wanted: &[u32]) -> Result<Vec<Spec>, String> {
    let Some(n) = points.first().and_then(|p| p.sweep.as_ref()).map(|s| s.points) else {
        return Err(format!("--points {}: the spec has no [sweep]", list(wanted)));
    };
    if let Some(bad) = wanted.iter().find(|&&i| i >= n) {
        return Err(format!("--points {}: the sweep has points 0 to {}, not {bad}", list(wanted), n - 1));
    }
    Ok(points.into_iter().filter(|p| p.sweep.as_ref().is_some_and(|s| wanted.contains(&s.index))).collect())
}

fn list(indices: &[u32]) -> String {
    indices.iter().map(u32::to_string).collect::<Vec<_>>().join(",")
}

/// The points as indices into each list: a grid's every combination, the first list
/// slowest, or a zip's pairs.
pub fn combine(mode: Mode, lengths: &[usize]) -> Result<Vec<Vec<usize>>, String> {
    match mode {
        Mode::Zip => {
            let n = lengths.first().copied().unwrap_or(0);
            if let Some(other) = lengths.iter().find(|&&l| l != n) {
                return Err(format!(
                    "sweep: mode = \"zip\" pairs lists of one length; they have {n} and {other} values"
                ));
            }
            check_points(n)?;
            Ok((0..n).map(|i| vec![i; lengths.len()]).collect())
        }
        Mode::Grid => {
            let total = lengths.iter().try_fold(1usize, |acc, &l| acc.checked_mul(l)).unwrap_or(usize::MAX);
            check_points(total)?;
            let mut points = vec![vec![]];
            for &len in lengths {
                points = points
                    .into_iter()
                    .flat_map(|p: Vec<usize>| {
                        (0..len).map(move |i| {
                            let mut q = p.clone();
                            q.push(i);
                            q
                        })
                    })
                    .collect();
            }
            Ok(points)
        }
    }
}

fn check_points(n: usize) -> Result<(), String> {
    if n > MAX_POINTS {
        return Err(format!("sweep: {n} points, more than the {MAX_POINTS} a sweep may have"));
    }
    Ok(())
}

/// Writes `value` at the dotted `key` of `table`: tables on the way are made when
/// missing; a number names an element of an array (`arms.1.strategy`).
pub fn set(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(format!("`{key}` is not a dotted key: expected names joined by dots"));
    }
    let (last, path) = parts.split_last().expect("split gives at least one part");
    let mut here = Slot::Table(table);
    let mut walked = String::new();
    for part in path {
        here = here.child(part, &walked)?;
        walked = if walked.is_empty() { (*part).to_owned() } else { format!("{walked}.{part}") };
    }
    match here {
        Slot::Table(t) => {
            t.insert((*last).to_owned(), value);
        }
        Slot::Array(a) => {
            let i = index(last, a.len(), &walked)?;
            a[i] = value;
        }
    }
    Ok(())
}

/// Where a dotted key's walk stands: in a table, or in an array.
enum Slot<'a> {
    Table(&'a mut toml::Table),
    Array(&'a mut Vec<toml::Value>),
}

impl<'a> Slot<'a> {
    fn child(self, part: &str, walked: &str) -> Result<Slot<'a>, String> {
        let shown = |p: &str| if walked.is_empty() { p.to_owned() } else { format!("{walked}.{p}") };
        let value = match self {
            Slot::Table(t) => {
                t.entry(part.to_owned()).or_insert_with(|| toml::Value::Table(toml::Table::new()))
            }
            Slot::Array(a) => {
                let i = index(part, a.len(), walked)?;
                &mut a[i]
            }
        };
        match value {
            toml::Value::Table(t) => Ok(Slot::Table(t)),
            toml::Value::Array(a) => Ok(Slot::Array(a)),
            other => Err(format!("`{}` is {other}, not a table", shown(part))),
        }
    }
}

fn index(part: &str, len: usize, walked: &str) -> Result<usize, String> {
    let i: usize =
        part.parse().map_err(|_| format!("`{walked}` is a list: `{part}` should be an index 0..{len}"))?;
    if i >= len {
        return Err(format!("`{walked}.{i}`: `{walked}` has {len} elements"));
    }
    Ok(i)
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = r#"
name = "regime"
task = "peg-slot"
trials = 20

[policies]
base = "sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }

[[arms]]
name = "pip"
policy = "base"
strategy = { name = "pip", sigma = 0.9 }
"#;

    fn with(sweep: &str) -> String {
        format!("{BASE}\n[sweep]\n{sweep}")
    }

    #[test]
    fn a_grid_varies_the_first_key_slowest() {
        assert_eq!(
            combine(Mode::Grid, &[2, 3]).unwrap(),
            [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]].map(|p| p.to_vec()).to_vec()
        );
        assert_eq!(combine(Mode::Zip, &[2, 2]).unwrap(), vec![vec![0, 0], vec![1, 1]]);
        assert!(combine(Mode::Zip, &[2, 3]).unwrap_err().contains("they have 2 and 3 values"));
        assert!(combine(Mode::Grid, &[100, 100]).unwrap_err().contains("10000 points"));
    }

    #[test]
    fn points_carry_their_values_names_and_distinct_ids() {
        let points =
            parse_points("s.toml", &with("trials = [10, 30]\n\"arms.1.strategy.sigma\" = [0.9, 0.5]\n"))
                .unwrap();
        assert_eq!(points.len(), 4);
        let got: Vec<(u32, f64, String)> = points
            .iter()
            .map(|p| {
                let sigma = match &p.arms[1].strategy {
                    crate::strategy::Strategy::Pip { sigma, .. } => *sigma,
                    other => panic!("{other:?}"),
                };
                (p.trials, sigma, p.name.clone())
            })
            .collect();
        assert_eq!(
            got,
            vec![
                (10, 0.9, "regime-p0".to_owned()),
                (10, 0.5, "regime-p1".to_owned()),
                (30, 0.9, "regime-p2".to_owned()),
                (30, 0.5, "regime-p3".to_owned())
            ]
        );
        let point = points[3].sweep.clone().unwrap();
        assert_eq!((point.sweep.as_str(), point.index, point.points), ("regime", 3, 4));
        assert_eq!(
            point.values,
            vec![
                ("trials".to_owned(), "30".to_owned()),
                ("arms.1.strategy.sigma".to_owned(), "0.5".to_owned())
            ]
        );
        let ids: std::collections::BTreeSet<String> = points.iter().map(Spec::id).collect();
        assert_eq!(ids.len(), 4);
        // The same sweep parses to the same points.
        let again =
            parse_points("s.toml", &with("trials = [10, 30]\n\"arms.1.strategy.sigma\" = [0.9, 0.5]\n"));
        assert_eq!(again.unwrap(), points);
    }

    #[test]
    fn selected_points_keep_their_whole_sweep_ids() {
        let text = with("trials = [10, 30]\n\"arms.1.strategy.sigma\" = [0.9, 0.5]\n");
        let all = parse_points("s.toml", &text).unwrap();
        let some = select_points(all.clone(), &[3, 1]).unwrap();
        assert_eq!(some, vec![all[1].clone(), all[3].clone()]);
        assert_eq!(
            select_points(all, &[1, 4]).unwrap_err(),
            "--points 1,4: the sweep has points 0 to 3, not 4"
        );
        let one = parse_points("s.toml", BASE).unwrap();
        assert_eq!(select_points(one, &[0]).unwrap_err(), "--points 0: the spec has no [sweep]");
    }

    #[test]
    fn a_spec_without_a_sweep_is_one_point_and_keeps_its_id() {
        let points = parse_points("s.toml", BASE).unwrap();
        assert_eq!(points, vec![super::super::parse("s.toml", BASE).unwrap()]);
        assert!(points[0].sweep.is_none());
    }

    #[test]
    fn tables_missing_from_the_base_are_made() {
        let points = parse_points("s.toml", &with("mode = \"zip\"\n\"idle.t\" = [8, 60]\n")).unwrap();
        assert_eq!(points.iter().map(|p| p.idle.unwrap().t).collect::<Vec<_>>(), vec![8, 60]);
    }

    fn error(sweep: &str) -> String {
        parse_points("s.toml", &with(sweep)).unwrap_err().to_string()
    }

    #[test]
    fn errors_name_the_sweep_entry_and_its_position() {
        // The base and `[sweep]` take 19 lines; entries start on line 20.
        let e = error("trials = [10]\n\"demos.pauses.max_stepz\" = [60, 400]\n");
        assert!(
            e.starts_with("s.toml:21:1: sweep entry 2 `demos.pauses.max_stepz`, value 1 of 2 (60): "),
            "{e}"
        );
        assert!(e.contains("unknown field `max_stepz`"), "{e}");
        let e = error("trials = [10, \"many\"]\n");
        assert!(e.starts_with("s.toml:20:1: sweep entry 1 `trials`, value 2 of 2 (\"many\"): "), "{e}");
        assert!(e.contains("invalid type: string \"many\""), "{e}");
        let e = error("trials = [10, 0]\n");
        assert!(e.starts_with("s.toml:20:1: sweep entry 1 `trials`, value 2 of 2 (0): "), "{e}");
        assert_eq!(error("trials = 10\n"), "s.toml:20:1: sweep.\"trials\" = 10: expected a list of values");
        assert!(
            error("\"trials.x\" = [1]\n").contains("sweep entry 1 `trials.x`: `trials` is 20, not a table")
        );
        assert!(error("\"arms.5.policy\" = [\"a\"]\n").contains("`arms.5`: `arms` has 2 elements"));
        assert!(error("mode = \"zip\"\ntrials = [1, 2]\nseed = [1]\n").contains("they have 2 and 1 values"));
        assert!(error("mode = \"all\"\ntrials = [1]\n").contains("expected \"grid\" or \"zip\""));
        assert!(error("name = [\"a\"]\n").contains("`name` cannot be swept"));
        assert!(error("mode = \"grid\"\n").contains("[sweep] names no key"));
    }

    #[test]
    fn a_plain_parse_refuses_a_sweep() {
        let e = super::super::parse("s.toml", &with("trials = [10, 30]\n")).unwrap_err().to_string();
        assert!(e.contains("[sweep]: this spec is a sweep"), "{e}");
    }
}
