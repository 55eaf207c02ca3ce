//! The switchboard (`kernels::tuning`, docs/architecture.md, "Tuning"): every knob's values are parsed and a
//! wrong one is refused with the variable named; `go-n3rdet info` prints every knob and rule; the binary refuses
//! a misspelt value before doing anything.

use std::process::Command;

use go_n3rdet::kernels::tuning::{KNOBS, parse, rules};

#[test]
fn every_knob_takes_its_values_and_refuses_others() {
    for k in KNOBS {
        assert_eq!(parse(&k, None), Ok(None));
        for v in k.values.split('|') {
            assert_eq!(parse(&k, Some(v)), Ok(Some(v)), "{}={v}", k.var);
        }
        let err = parse(&k, Some("bogus")).unwrap_err();
        assert!(err.contains(k.var) && err.contains(k.values), "{err}");
    }
}

fn binary() -> Command {
    Command::new(env!("CARGO_BIN_EXE_go-n3rdet"))
}

#[test]
fn info_prints_every_knob_and_rule_and_a_wrong_value_is_refused() {
    let out = binary()
        .arg("info")
        .env("GO_N3RDET_DIRECT_CONV", "off")
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for k in KNOBS {
        assert!(text.contains(k.var), "info lacks {}", k.var);
    }
    assert!(text.contains("GO_N3RDET_DIRECT_CONV=off"), "{text}");
    for (name, v) in rules() {
        assert!(text.contains(&format!("{name} = {v}")), "info lacks {name}");
    }
    let bad = binary()
        .arg("info")
        .env("GO_N3RDET_GEMM", "avx")
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    let err = String::from_utf8(bad.stderr).unwrap();
    assert!(
        err.contains("GO_N3RDET_GEMM") && err.contains("faer|avx2|avx512"),
        "{err}"
    );
    assert!(bad.stdout.is_empty());
}
