//! The malformed-spec corpus (tests/fixtures/specs/bad, sweeps included): each spec fails with the
//! message in its `.err` file, which names the file, line, column and key and says
//! what is allowed. `FLYWHEEL_BLESS=1 cargo test specs` rewrites the `.err` files
//! (review the diff).

use std::path::Path;

#[test]
fn malformed_specs_fail_with_their_messages() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/specs");
    let good = std::fs::read_to_string(dir.join("base.toml")).unwrap();
    flywheel_core::spec::parse("base.toml", &good).expect("the corpus's base spec is valid");
    let bless = std::env::var_os("FLYWHEEL_BLESS").is_some();
    let mut cases: Vec<_> = std::fs::read_dir(dir.join("bad"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    cases.sort();
    assert!(cases.len() >= 25, "{} cases", cases.len());
    let mut mismatches = Vec::new();
    for path in &cases {
        let name = format!("bad/{}", path.file_name().unwrap().to_string_lossy());
        let text = std::fs::read_to_string(path).unwrap();
        let got = match flywheel_core::spec::parse_points(&name, &text) {
            Ok(_) => format!("{name}: accepted, but it should fail"),
            Err(e) => e.to_string(),
        };
        let expected_path = path.with_extension("err");
        if bless {
            std::fs::write(&expected_path, format!("{got}\n")).unwrap();
            continue;
        }
        let want = std::fs::read_to_string(&expected_path).unwrap_or_default();
        if want.trim_end() != got {
            mismatches.push(format!("{name}\n  want: {}\n   got: {got}", want.trim_end()));
        }
        assert!(got.starts_with(&format!("{name}:")), "{got}: the message must start with file:line:col");
    }
    assert!(mismatches.is_empty(), "{} mismatches:\n{}", mismatches.len(), mismatches.join("\n"));
}
