//! The spec parser's and checks' tests: the good spec, each error with its position,
//! and replicate expansion.

mod parse {
    use super::super::*;

    const GOOD: &str = r#"
name = "strategies"
task = "peg-slot"
seed = 7
trials = 20

[policies]
base = "policies/base"
other = "sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }

[[arms]]
name = "pip"
policy = "other"
strategy = { name = "pip", sigma = 0.9 }
"#;

    #[test]
    fn a_good_spec_with_defaults() {
        let spec = parse("good.toml", GOOD).unwrap();
        assert_eq!((spec.trials, spec.batch, spec.confidence, spec.keep), (20, 10, 0.9, Keep::None));
        assert_eq!(spec.policies["base"], PolicyRef::Path("policies/base".into()));
        assert!(matches!(spec.policies["other"], PolicyRef::Artifact(ref h) if h.len() == 64));
        assert_eq!(spec.arms[1].strategy.name(), "pip");
        assert_eq!(spec.execution, ExecutionSpec::default());
    }

    fn error(text: &str) -> String {
        parse("bad.toml", text).unwrap_err().to_string()
    }

    /// A served policy is a table; a bad one says what is wrong with its key and
    /// position; arms on it can neither improve nor run pause-filtered, since flywheel
    /// trains neither.
    #[test]
    fn served_policies_parse_and_their_arms_are_checked() {
        let served = |table: &str| {
            GOOD.replace(
                "other = \"sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff\"",
                &format!("other = {table}"),
            )
        };
        let spec =
            parse("good.toml", &served("{ served = \"http://gpu:50061\", token_env = \"TOKEN\" }")).unwrap();
        assert_eq!(
            spec.policies["other"],
            PolicyRef::Served { url: "http://gpu:50061".into(), id: None, token_env: Some("TOKEN".into()) }
        );
        let e = error(&served("{ served = \"gpu:50061\" }"));
        assert!(
            e.starts_with(
                "bad.toml:9:9: policies.other: served = \"gpu:50061\": expected an http:// or https:// URL"
            ),
            "{e}"
        );
        let e = error(&served("{ served = \"http://gpu:1\", model = \"act\" }"));
        assert!(e.contains("policies.other: unknown key \"model\" (expected served, id, token_env)"), "{e}");
        let e = error(&served("{ id = \"x\" }"));
        assert!(e.contains("policies.other: a table without served"), "{e}");
        let e = error(&served("3"));
        assert!(e.ends_with("policies.other: expected a path, sha256:<hex> or { served = \"http://HOST:PORT\" }, not the integer 3"), "{e}");
        let improving = served("{ served = \"http://gpu:1\" }").replace(
            "strategy = { name = \"pip\", sigma = 0.9 }",
            "strategy = { name = \"pip\", sigma = 0.9 }\nimprove = { recipe = \"bc\" }",
        ) + "\n[rounds]\ncount = 1\nrollouts = 4\n";
        let e = error(&improving);
        assert!(
            e.contains(
                "arm \"pip\": policy \"other\" is served at http://gpu:1, and flywheel fine-tunes only"
            ),
            "{e}"
        );
        let filtered = served("{ served = \"http://gpu:1\" }").replace(
            "strategy = { name = \"pip\", sigma = 0.9 }",
            "strategy = { name = \"pause-filtered\" }",
        );
        let e = error(&filtered);
        assert!(e.contains("arm \"pip\": pause-filtered runs a policy flywheel trained"), "{e}");
    }

    /// A given policy's rounds may replay flywheel's demonstrations; demonstrations
    /// that nothing uses are refused.
    #[test]
    fn demos_are_for_a_training_or_for_rounds_that_replay_them() {
        let improving = GOOD.replace(
            "strategy = { name = \"pip\", sigma = 0.9 }",
            "strategy = { name = \"pip\", sigma = 0.9 }\nimprove = { recipe = \"bc\" }",
        );
        let text = format!("{improving}\n[demos]\nepisodes = 10\n\n[rounds]\ncount = 1\nrollouts = 4\n");
        let spec = parse("good.toml", &text).unwrap();
        assert_eq!(spec.round_data(), Some(RoundData::DemosAndRollouts));
        assert!(spec.train.is_empty());
        let e = error(&text.replace("rollouts = 4", "rollouts = 4\ndata = \"rollouts\""));
        assert!(
            e.ends_with("[demos] are collected but neither a [train.NAME] nor the rounds' data uses them"),
            "{e}"
        );
    }

    /// `[demos] from` is a path or a bundle's hash, stored as the string it was
    /// written as; beside it, what scripts demonstrations is refused by name; a spec
    /// without it keeps its id (nothing new in its canonical JSON).
    #[test]
    fn recorded_demos_are_a_path_or_a_hash_and_exclude_scripted_ones() {
        let improving = GOOD.replace(
            "strategy = { name = \"pip\", sigma = 0.9 }",
            "strategy = { name = \"pip\", sigma = 0.9 }\nimprove = { recipe = \"bc\" }",
        ) + "\n[rounds]\ncount = 1\nrollouts = 4\n";
        let with = |demos: &str| format!("{improving}\n[demos]\n{demos}\n");
        let spec = parse("good.toml", &with("from = \"teleop/demos\"")).unwrap();
        let demos = spec.demos.as_ref().unwrap();
        assert_eq!(demos.from, Some(DemoSource::Path("teleop/demos".into())));
        assert_eq!(demos.episodes, 0);
        let hash = "AB".repeat(32);
        let spec = parse("good.toml", &with(&format!("from = \"sha256:{hash}\""))).unwrap();
        let from = spec.demos.as_ref().unwrap().from.clone().unwrap();
        assert_eq!(from, DemoSource::Artifact(hash.to_ascii_lowercase()));
        let json = serde_json::to_value(&spec).unwrap();
        assert_eq!(json["demos"]["from"], format!("sha256:{}", hash.to_ascii_lowercase()));
        let back: Spec = serde_json::from_value(json).unwrap();
        assert_eq!(back, spec, "the stored spec reads back");

        let scripted = parse("good.toml", &with("episodes = 10")).unwrap();
        assert!(serde_json::to_value(&scripted).unwrap()["demos"].get("from").is_none());

        for (extra, named) in [
            ("episodes = 10", "episodes = 10"),
            ("seed = 3", "seed = 3"),
            ("batch = 5", "batch = 5"),
            ("pauses = { max_steps = 400 }", "[demos.pauses]"),
        ] {
            let e = error(&with(&format!("from = \"teleop\"\n{extra}")));
            assert!(
                e.contains(&format!(
                    "[demos]: from = \"teleop\" gives recorded demonstrations, and {named} scripts them: give one or the other"
                )),
                "{e}"
            );
        }
        let e = error(&with("from = \"sha256:abc\""));
        assert!(e.contains("`sha256:abc` is not a 64-digit hex SHA-256"), "{e}");
    }

    #[test]
    fn errors_name_file_line_key_and_allowed_values() {
        assert_eq!(
            error(&GOOD.replace("task = \"peg-slot\"", "task = \"peg\"")),
            "bad.toml:3:8: task = \"peg\" is unknown: expected one of peg-slot, aloha-insertion, aloha-transfer-cube"
        );
        let e = error(&GOOD.replace("seed = 7", "sede = 7"));
        assert!(e.starts_with("bad.toml:4:1: unknown field `sede`, expected one of"), "{e}");
        let e = error(&GOOD.replace("policy = \"other\"", "policy = \"missing\""));
        assert_eq!(
            e,
            "bad.toml:18:10: arm \"pip\": policy = \"missing\" is not in [policies] or [train] (base, other)"
        );
        let e = error(&GOOD.replace("sigma = 0.9", "sigma = 1.9"));
        assert!(e.starts_with("bad.toml:19:12: arm \"pip\": pip: sigma = 1.9 is invalid"), "{e}");
        let e = error(&GOOD.replace("name = \"pip\"", "name = \"base\""));
        assert!(e.contains("arm \"base\" is defined twice"), "{e}");
        let e = error(&GOOD.replace("trials = 20", "trials = -1"));
        assert!(e.starts_with("bad.toml:5:10:"), "{e}");
        let e = error(&GOOD.replace("sha256:00", "sha256:zz"));
        assert!(
            e.contains("policies.other: `sha256:zz") && e.contains("expected a path or sha256:<hex>"),
            "{e}"
        );
    }

    /// A list of the wrong length inside an inline table names its key and points at it.
    #[test]
    fn a_wrong_length_list_names_its_key() {
        let text = GOOD.replace(
            "{ name = \"pip\", sigma = 0.9 }",
            "{ name = \"pip\", perturbation = \"retreat\", offset = [0.0, 0.05] }",
        );
        let e = error(&text);
        assert_eq!(e, "bad.toml:19:54: strategy.offset: invalid length 2, expected an array of length 3");
    }

    #[test]
    fn line_and_column_are_one_based() {
        assert_eq!(line_col("ab\ncd", 0), (1, 1));
        assert_eq!(line_col("ab\ncd", 4), (2, 2));
        let spec = "name = \"x\"\n[policies]\nother = \"a\"\nbase = \"dir/p\"\n[[arms]]\nbase = 1\n";
        assert_eq!(policy_position(spec, "base"), Some((4, 8)));
        assert_eq!(policy_position(spec, "missing"), None);
        // Columns count characters: `x` is the 6th character but the 7th byte.
        assert_eq!(line_col("né = x", "né = ".len()), (1, 6));
    }

    #[test]
    fn keep_policies() {
        assert!(Keep::All.keeps(true) && Keep::Failures.keeps(false) && !Keep::Failures.keeps(true));
        assert!(!Keep::None.keeps(false));
    }
}

mod replicates {
    use super::super::*;

    const SPEC: &str = r#"
name = "replicated"
task = "peg-slot"
trials = 10
replicates = 3

[demos]
episodes = 20

[train.base]
seed = 4

[policies]
given = "sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[rounds]
count = 1
rollouts = 4

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }
improve = { recipe = "bc" }

[[arms]]
name = "pip"
policy = "base"
strategy = { name = "pip" }
improve = { recipe = "pmpo", collect = "pip" }

[[arms]]
name = "given"
policy = "given"
strategy = { name = "base" }
"#;

    /// Each replicate trains its own draw of every trained policy, from the written seed
    /// and then derived ones; every arm on a trained policy runs once per replicate, in
    /// replicate order, collecting within its replicate; arms on given policies once.
    #[test]
    fn replicates_expand_trainings_and_arms() {
        let spec = parse("r.toml", SPEC).unwrap();
        let seeds: Vec<(&str, u64)> = spec.train.iter().map(|(k, c)| (k.as_str(), c.seed)).collect();
        assert_eq!(
            seeds,
            [
                ("base/draw0", 4),
                ("base/draw1", crate::rng::derive_seed(4, 1)),
                ("base/draw2", crate::rng::derive_seed(4, 2))
            ]
        );
        let arms: Vec<(&str, &str)> =
            spec.arms.iter().map(|a| (a.name.as_str(), a.policy.as_str())).collect();
        assert_eq!(
            arms,
            [
                ("base/draw0", "base/draw0"),
                ("pip/draw0", "base/draw0"),
                ("given", "given"),
                ("base/draw1", "base/draw1"),
                ("pip/draw1", "base/draw1"),
                ("base/draw2", "base/draw2"),
                ("pip/draw2", "base/draw2"),
            ]
        );
        assert_eq!(spec.arms[4].improve.as_ref().unwrap().collect.as_deref(), Some("pip/draw1"));
        assert_eq!(spec.arms[4].replicate, Some(Replicate { arm: "pip".into(), index: 1 }));
        assert_eq!(spec.arms[2].replicate, None);
        assert_eq!(spec.clone().expanded(), spec, "expanding twice changes nothing");
        spec.check().unwrap();
    }

    #[test]
    fn one_replicate_is_the_spec_as_written_and_bounds_are_checked() {
        let one = parse("r.toml", &SPEC.replace("replicates = 3", "replicates = 1")).unwrap();
        let none = parse("r.toml", &SPEC.replace("replicates = 3\n", "")).unwrap();
        assert_eq!(one, none);
        assert_eq!(one.id(), none.id());
        assert!(one.train.contains_key("base") && one.arms.iter().all(|a| a.replicate.is_none()));
        let err = parse("r.toml", &SPEC.replace("replicates = 3", "replicates = 11")).unwrap_err();
        assert_eq!(err.to_string(), "r.toml:5:14: replicates = 11: expected 1 to 10");
    }
}

mod stopping {
    use super::super::*;

    const SPEC: &str = r#"
name = "stopping"
task = "peg-slot"
trials = 400

[policies]
base = "sha256:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }

[[arms]]
name = "noise"
policy = "base"
strategy = { name = "noise", std = 0.1 }
"#;

    fn with(table: &str) -> String {
        format!("{SPEC}\n[stopping]\n{table}\n")
    }

    /// `rule = "fixed"` is the default and keeps the experiment's id; `"anytime"` reads
    /// its settings, with defaults.
    #[test]
    fn fixed_is_the_default_and_anytime_reads_its_keys() {
        let none = parse("s.toml", SPEC).unwrap();
        let fixed = parse("s.toml", &with("rule = \"fixed\"")).unwrap();
        assert_eq!((fixed.stopping, fixed.id()), (None, none.id()));
        assert_eq!(none.stop_rule(0), None);
        let spec = parse("s.toml", &with("rule = \"anytime\"\nprecision = 0.03\nmin_trials = 50")).unwrap();
        let rule = spec.stop_rule(0).unwrap();
        assert_eq!((rule.precision, rule.min_trials, rule.max_trials, rule.confidence), (0.03, 50, 400, 0.9));
        let defaults =
            parse("s.toml", &with("rule = \"anytime\"\ndecide = \"vs-first\"\nmax_trials = 400")).unwrap();
        let rule = defaults.stop_rule(0).unwrap();
        assert_eq!((rule.precision, rule.min_trials), (0.0, DEFAULT_MIN_TRIALS));
        assert_ne!(defaults.id(), none.id());
    }

    /// `sequence` and `family` left at their defaults keep the experiment's id (stored
    /// experiments stop where they stopped); others change it and reach the rule.
    #[test]
    fn sequence_and_family_keep_the_id_at_their_defaults() {
        use crate::spec::{Family, SequenceKind};
        let anytime = parse("s.toml", &with("rule = \"anytime\"")).unwrap();
        let defaults = parse(
            "s.toml",
            &with("rule = \"anytime\"\nsequence = \"empirical-bernstein\"\nfamily = \"none\""),
        )
        .unwrap();
        assert_eq!(defaults.id(), anytime.id());
        let rule = defaults.stop_rule(0).unwrap();
        assert_eq!((rule.sequence, rule.difference_confidence), (SequenceKind::EmpiricalBernstein, 0.9));
        let betting =
            parse("s.toml", &with("rule = \"anytime\"\nsequence = \"betting\"\nfamily = \"round\"")).unwrap();
        assert_ne!(betting.id(), anytime.id());
        let stopping = betting.stopping.unwrap();
        assert_eq!((stopping.sequence, stopping.family), (SequenceKind::Betting, Family::Round));
        // One arm is compared with base: a family of one holds at the spec's level.
        assert_eq!((betting.family_size(0), betting.stop_rule(0).unwrap().difference_confidence), (1, 0.9));
    }

    /// `paired_interval` defaults to Newcombe's and, left out or written at its default,
    /// keeps the experiment's id (the interval is a view of the recorded trials); Wald's
    /// must be asked for by name; anything else is refused with the key and the value.
    #[test]
    fn the_paired_interval_is_newcombe_unless_wald_is_named() {
        use crate::stats::PairedInterval;
        let plain = parse("s.toml", SPEC).unwrap();
        assert_eq!(plain.paired_interval, PairedInterval::Newcombe);
        let named = parse("s.toml", &format!("paired_interval = \"newcombe\"\n{SPEC}")).unwrap();
        assert_eq!(named.id(), plain.id());
        assert!(!serde_json::to_string(&named).unwrap().contains("paired_interval"));
        let wald = parse("s.toml", &format!("paired_interval = \"wald\"\n{SPEC}")).unwrap();
        assert_eq!(wald.paired_interval, PairedInterval::Wald);
        assert_ne!(wald.id(), plain.id());
        let err = parse("s.toml", &format!("paired_interval = \"tango\"\n{SPEC}")).unwrap_err().to_string();
        assert!(err.contains("s.toml") && err.contains("paired_interval") && err.contains("tango"), "{err}");
    }

    /// `[placement] train = "any"` is the default and keeps the experiment's id; the
    /// others are kept, and place the trainings.
    #[test]
    fn placement_any_is_the_default() {
        use crate::schedule::Placement;
        let none = parse("s.toml", SPEC).unwrap();
        let placed =
            |train: &str| parse("s.toml", &format!("{SPEC}\n[placement]\ntrain = \"{train}\"\n")).unwrap();
        let any = placed("any");
        assert_eq!((any.placement, any.id()), (None, none.id()));
        assert_eq!(none.train_placement(), Placement::Any);
        let gpu = placed("gpu");
        assert_eq!(gpu.train_placement(), Placement::Gpu);
        assert_ne!(gpu.id(), none.id());
        assert_eq!(placed("cpu").train_placement(), Placement::Cpu);
    }

    #[test]
    fn errors_name_the_table_and_the_value() {
        let error = |table: &str| parse("s.toml", &with(table)).unwrap_err().to_string();
        assert_eq!(
            error("rule = \"anytime\"\nprecision = 1.5"),
            "s.toml:19:1: [stopping]: precision = 1.5: expected a half-width between 0 and 1 (0.03 for 3 points)"
        );
        assert_eq!(
            error("rule = \"anytime\"\nmin_trials = 401"),
            "s.toml:19:1: [stopping]: min_trials = 401: expected 1 to the spec's trials (400)"
        );
        assert_eq!(
            error("rule = \"anytime\"\nmax_trials = 1000"),
            "s.toml:19:1: [stopping]: max_trials = 1000: an arm runs at most the spec's trials (400): set trials = 1000 instead"
        );
        assert_eq!(
            error("rule = \"fixed\"\nmin_trials = 10"),
            "s.toml:19:1: [stopping]: min_trials is a setting of rule = \"anytime\": rule = \"fixed\" runs every trial"
        );
        let e = error("rule = \"sometimes\"");
        assert!(
            e.starts_with("s.toml:20:8: rule: unknown variant `sometimes`, expected `fixed` or `anytime`"),
            "{e}"
        );
        assert_eq!(
            error("rule = \"fixed\"\nfamily = \"experiment\""),
            "s.toml:19:1: [stopping]: family is a setting of rule = \"anytime\": rule = \"fixed\" runs every trial"
        );
        let e = error("rule = \"anytime\"\nsequence = \"hoeffding\"");
        assert!(
            e.starts_with("s.toml:21:12: sequence: unknown variant `hoeffding`, expected `empirical-bernstein` or `betting`"),
            "{e}"
        );
        let e = error("rule = \"anytime\"\nfamily = \"all\"");
        assert!(
            e.contains("family: unknown variant `all`, expected one of `none`, `round`, `experiment`"),
            "{e}"
        );
        let e = error("rule = \"anytime\"\ndecide = \"best\"");
        assert!(e.contains("unknown variant `best`, expected `vs-first`"), "{e}");
        let e = error("rule = \"anytime\"\nalpha = 0.1");
        assert!(e.contains("unknown field `alpha`"), "{e}");
        let one_arm =
            SPEC[..SPEC.rfind("[[arms]]").unwrap()].to_owned() + "\n[stopping]\nrule = \"anytime\"\n";
        let e = parse("s.toml", &one_arm).unwrap_err().to_string();
        assert!(
            e.ends_with(
                "[stopping]: rule = \"anytime\" compares each arm with the first, but the spec has one arm"
            ),
            "{e}"
        );
    }
}

mod models {
    use super::super::*;
    use crate::job::{ActConfig, Model};

    const SPEC: &str = r#"
name = "act"
task = "aloha-transfer-cube"
trials = 10

[demos]
episodes = 20

[train.base]
seed = 4

[[arms]]
name = "base"
policy = "base"
strategy = { name = "base" }
"#;

    fn with_train(table: &str) -> String {
        SPEC.replace("[train.base]\nseed = 4\n", &format!("[train.base]\nseed = 4\n{table}\n"))
    }

    /// A training names no model: the MLP with its recipe, serialised as before ACT
    /// existed (no model, no act key), so stored experiments keep their ids.
    #[test]
    fn the_mlp_is_the_default_and_serialises_as_before() {
        let spec = parse("m.toml", SPEC).unwrap();
        let config = &spec.train["base"];
        assert_eq!(config.model(), Model::Mlp);
        assert_eq!(
            (config.epochs, config.batch, config.lr, config.warmup_steps, config.select_every),
            (60, 256, 1e-3, 500, 10)
        );
        let json = serde_json::to_string(config).unwrap();
        assert!(!json.contains("\"act\"") && !json.contains("\"model\""), "{json}");
        assert_eq!(
            json,
            r#"{"chunk":50,"hidden":[256,256],"epochs":60,"batch":256,"lr":0.001,"weight_decay":0.0001,"warmup_steps":500,"ema_power":0.75,"ema_max":0.9999,"min_scale":0.01,"select_trials":50,"select_every":10,"val_fraction":0.1,"seed":4}"#
        );
        let explicit = parse("m.toml", &with_train("model = \"mlp\"")).unwrap();
        assert_eq!(explicit.id(), spec.id());
    }

    /// `model = "act"` takes ACT's sizes and recipe defaults; a key given overrides
    /// them; the config goes through JSON (a job's payload) unchanged.
    #[test]
    fn act_takes_its_own_defaults_and_round_trips() {
        let spec = parse("m.toml", &with_train("model = \"act\"\nepochs = 3")).unwrap();
        let config = &spec.train["base"];
        assert_eq!(config.model(), Model::Act);
        assert_eq!(config.act, Some(ActConfig::default()));
        let act = Model::Act.defaults();
        assert_eq!((config.epochs, config.batch, config.lr), (3, act.batch, act.lr));
        let json = serde_json::to_string(config).unwrap();
        assert!(json.contains(r#""act":{"d_model":256,"heads":8,"ff":1024"#), "{json}");
        let back: TrainConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(&back, config);
        let sized =
            parse("m.toml", &with_train("model = \"act\"\nact = { d_model = 128, enc_layers = 4 }")).unwrap();
        let sizes = sized.train["base"].act.clone().unwrap();
        assert_eq!((sizes.d_model, sizes.enc_layers, sizes.ff), (128, 4, 1024));
        assert_ne!(sized.id(), spec.id());
    }

    /// Mismatched keys are refused with the table's position and what to do.
    #[test]
    fn mismatched_and_bad_act_keys_are_refused() {
        let e =
            parse("m.toml", &with_train("model = \"mlp\"\nact = { d_model = 128 }")).unwrap_err().to_string();
        assert!(e.starts_with("m.toml:") && e.contains("act: ACT's sizes, but model = \"mlp\""), "{e}");
        let e = parse("m.toml", &with_train("model = \"act\"\nhidden = [64]")).unwrap_err().to_string();
        assert!(e.contains("hidden: the MLP's widths"), "{e}");
        let e = parse("m.toml", &with_train("model = \"transformer\"")).unwrap_err().to_string();
        assert!(e.contains("unknown variant `transformer`, expected `mlp` or `act`"), "{e}");
        let e = parse("m.toml", &with_train("act = { d_model = 100, heads = 8 }")).unwrap_err().to_string();
        assert!(e.contains("act.d_model = 100: expected a multiple of act.heads = 8"), "{e}");
        let e = parse("m.toml", &with_train("act = { dropout = 1.5 }")).unwrap_err().to_string();
        assert!(e.contains("act.dropout = 1.5: expected a probability in [0, 1)"), "{e}");
        let e = parse("m.toml", &with_train("act = { width = 3 }")).unwrap_err().to_string();
        assert!(e.contains("unknown field `width`"), "{e}");
    }
}
