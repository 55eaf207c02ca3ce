//! Our whole training pass against the PyTorch port's, without Python: fixtures/torch_trace/golden.safetensors
//! holds the port's f64 activations, losses and gradients of one pass of `fixtures/torch_trace/config.toml`
//! (`tiny` at reduced sizes, every module of the full method on), made by fixtures/torch_trace/make_fixture.py
//! from our trace of it. Here we run that pass again, check that its inputs and parameters are the fixture's,
//! and compare everything else at rtol 1e-9 (docs/trace-format.md, "Checking another backend").

use std::collections::HashMap;
use std::path::Path;

use go_n3rdet::config::Config;
use go_n3rdet::interchange::{compare_traces_with, write_trace};
use go_n3rdet::nn::weights::read_safetensors;
use go_n3rdet::train::collective::fnv1a;

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/fixtures/torch_trace/golden.safetensors"
);
const REGENERATE: &str =
    "regenerate it with fixtures/torch_trace/make_fixture.py (its docstring says how)";

/// The per-group absolute tolerances of the comparison (interop/pytorch/check_all.py, `ATOL`).
fn atol_groups() -> Vec<(String, f64)> {
    [("act.", 1e-12), ("loss.", 1e-12), ("grad.", 1e-10)]
        .map(|(p, t)| (p.to_string(), t))
        .to_vec()
}

fn meta(m: &HashMap<String, String>, key: &str) -> String {
    m.get(key)
        .unwrap_or_else(|| panic!("the fixture lacks metadata '{key}'; {REGENERATE}"))
        .clone()
}

#[test]
fn our_pass_equals_the_pytorch_port_at_rtol_1e_9() {
    let (_, gm) = read_safetensors(Path::new(FIXTURE)).unwrap();
    assert_eq!(meta(&gm, "format"), "go-n3rdet-torch-fixture-1");
    let cfg = Config::from_toml(&meta(&gm, "config"), "the fixture's config").unwrap();
    let seed: u64 = meta(&gm, "seed").parse().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("ours.safetensors");
    write_trace::<f64>(&cfg, seed, &ours).unwrap();

    // the same parameters: our seeded initialisation has the fingerprint the fixture was made from
    let (arrays, om) = read_safetensors(&ours).unwrap();
    let by_name: HashMap<&str, _> = arrays.iter().map(|a| (a.name.as_str(), a)).collect();
    let params = om["order"].lines().filter(|n| n.starts_with("param."));
    let bytes: Vec<u8> = params
        .flat_map(|n| by_name[n].data.iter().flat_map(|x| x.to_le_bytes()))
        .collect();
    assert_eq!(
        format!("{:016x}", fnv1a(bytes)),
        meta(&gm, "param_fnv1a"),
        "our initialisation of the fixture's config changed; {REGENERATE}"
    );

    let c = compare_traces_with(Path::new(FIXTURE), &ours, 1e-9, 0.0, &atol_groups()).unwrap();
    // the same inputs, bit for bit: the room, the views, the cameras, the boxes and every draw
    let inputs: Vec<_> = c
        .tensors
        .iter()
        .filter(|t| t.name.starts_with("input."))
        .collect();
    assert!(inputs.len() >= 11, "{} inputs compared", inputs.len());
    for t in &inputs {
        assert_eq!(
            t.max_abs, 0.0,
            "{} differs from the fixture's; {REGENERATE}",
            t.name
        );
    }
    // every activation, loss and gradient of the port, and nothing of ours left unchecked
    let checked = c.tensors.len() - inputs.len();
    assert!(checked >= 120, "only {checked} tensors compared");
    let unchecked: Vec<_> = c
        .only_in_b
        .iter()
        .filter(|n| !n.starts_with("param."))
        .collect();
    assert!(
        c.only_in_a.is_empty() && unchecked.is_empty(),
        "names on one side only: {:?} / {unchecked:?}",
        c.only_in_a
    );
    let bad: Vec<String> = c
        .tensors
        .iter()
        .filter(|t| t.exceeds)
        .map(|t| {
            format!(
                "{} (max abs {:.2e}, rel {:.2e})",
                t.name, t.max_abs, t.max_rel
            )
        })
        .collect();
    assert!(bad.is_empty(), "outside rtol 1e-9: {bad:?}");
    // the total loss agrees far below the tolerance; a pass with one module changed would not
    let total = c.tensors.iter().find(|t| t.name == "loss.total").unwrap();
    assert!(total.max_rel < 1e-12, "loss.total rel {:e}", total.max_rel);
}
